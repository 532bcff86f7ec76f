"""sdca_models: BEV-Net, its data, training, evaluation, baselines and the ``sdca`` application.

A thin layer over :mod:`sdca_geom`: the warp, scale factor and plane-height groups are called from
there, never re-implemented here. Rooms, lowest first (each may import only the rooms before it;
``docs/architecture.md``):

* ``network`` — BEV-Net, backbones, loss;
* ``data`` — CityUHK-X-BEV scene files, the synthetic generator;
* ``evaluation`` — the protocol on a data set, the Table 1 baselines;
* ``training`` — config, the staged trainer, checkpoints, DDP;
* ``app`` — the ``sdca`` command line and the analysis of camera images.

``plotting`` (matplotlib setup) may be used by every room.
"""

__version__ = "0.1.0"

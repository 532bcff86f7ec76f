"""sdca_models: BEV-Net, its losses, data sets, training, evaluation, baselines and the ``sdca`` CLI.

A thin layer over :mod:`sdca_geom`: the warp, scale factor and plane-height groups are called from
there, never re-implemented here.
"""

__version__ = "0.1.0"

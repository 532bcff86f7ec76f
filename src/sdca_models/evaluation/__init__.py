"""The evaluation room: the SDCA protocol on a data set (paper §5.2), the baselines of Table 1, pictures.

Lives here: ``protocol`` (the protocol's settings), ``evaluate`` (scoring predictors over a data set, the
Table 1 columns, reports), ``baselines`` (CC and DET pipelines, oracles), ``compare`` (paired-bootstrap
differences of two evaluations), ``pictures`` (evaluation pictures).

May import: :mod:`sdca_geom`, the network and data rooms, :mod:`sdca_models.plotting`. Never training or
the application.
"""

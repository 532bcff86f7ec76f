"""The training room: the staged recipe of paper §5.1.

Lives here, one job per module: ``config`` (the strict TOML/YAML config), ``stages`` (the stage plan of
each epoch), ``datasets`` (the run's datasets and its generated synthetic data), ``runlog`` (log.jsonl and
the CSV logs), ``trainer`` (the :class:`~sdca_models.training.trainer.Trainer` loop and ``train``),
``checkpoint`` (atomic, verified checkpoints), ``loading`` (a trained model from its checkpoint),
``distributed`` (torchrun DDP), ``runtime`` (machine-dependent choices), ``plots`` (training curves).

May import: :mod:`sdca_geom`, the network, data and evaluation rooms, :mod:`sdca_models.plotting`. Never
the application.
"""

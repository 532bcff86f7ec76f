"""The training room: the staged recipe of paper §5.1.

Lives here: ``config`` (the strict TOML/YAML config), ``train`` (the trainer and the stage plan),
``checkpoint`` (atomic, verified checkpoints), ``distributed`` (torchrun DDP), ``plots`` (training curves).

May import: :mod:`sdca_geom`, the network, data and evaluation rooms, :mod:`sdca_models.plotting`. Never
the application.
"""

"""The network room: BEV-Net (paper §4, supplement C), its backbones and its loss (§4.4).

Lives here: ``bevnet`` (head, feet and pose branches, the group BEV-Transform, the BEV decoder, presets),
``backbones`` (VGG front end, ResNet, the local-file weight loader), ``losses`` (the multi-task loss).

May import: :mod:`sdca_geom`, torch. Never data, training, evaluation or the application.
"""

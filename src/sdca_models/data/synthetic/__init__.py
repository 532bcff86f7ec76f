r"""Synthetic crowd scenes in the CityUHK-X-BEV format: the project's embedded default data.

Each *scene* is a place (ground texture, buildings, sun) seen by a camera whose base pose is drawn over the
CityUHK-X range (pitch 10°–65° below the horizon, height 2.2–16 m, field of view 57.7° × 44.6°); its
images vary the pose slightly (the paper's supplement notes that poses vary within a scene) and show
different people. People stand on the ground, singles and groups of 2–6 with spacings below and above the
1.5 m safe distance, and are 3-D bodies (legs, shoes, torso, arms, head) made of ellipsoids. An
ellipsoid's image under a pinhole camera is exactly an ellipse (its dual quadric projects to the dual
conic :math:`C^* = P Q^* P^\top`), so the bodies are drawn exactly with the camera model, far to near
(painter's algorithm), and occlusion is real: the per-person ``feet_visible`` flag is read from the final
owner of the shoe pixels.

Every geometric quantity comes from :mod:`sdca_geom`: the intrinsics (``GroundCamera.from_fov``), the
3×4 projection (assembled from ``image_from_world`` at two plane heights), the ground coordinates of every
pixel (``image_to_world``), the annotations (``world_to_image``, heads with per-person plane heights), the
BEV coordinates (``world_to_bev``), the maps (``render_heatmap``, σ = 5 px) and the ROI (BEV pixels seen by
the image, ``bev_to_image``). File schema: :mod:`sdca_models.data.h5io`; decisions: ``docs/data.md``.

Deterministic for a seed: scene ``i`` draws from ``numpy.random.default_rng([seed, i])`` and image ``j`` of
it from ``default_rng([seed, i, j])``, so the result does not depend on the number of worker processes.

Modules, in the order they build on each other (each imports only those before it, never this package):
``config`` (:class:`SynthConfig`, presets) · ``camera`` (pinhole helpers) · ``poses`` (base pose and
jitter) · ``scene`` (:class:`Scene`: the place) · ``crowds`` (:class:`People`) · ``bodies`` (ellipsoids and
their exact images) · ``background`` (ground, buildings, sky) · ``render`` (one image) · ``arrays`` (a
scene's file arrays) · ``writer`` (a data set on disk, worker processes) · ``preview`` (a PNG).
"""

from sdca_models.data.synthetic.arrays import generate_scene, scene_arrays, scene_stats
from sdca_models.data.synthetic.background import render_background
from sdca_models.data.synthetic.bodies import BodyParts, body_parts, ellipsoid_conics
from sdca_models.data.synthetic.camera import make_camera, projection_matrix
from sdca_models.data.synthetic.config import PRESETS, SynthConfig, with_overrides
from sdca_models.data.synthetic.crowds import People, sample_people
from sdca_models.data.synthetic.poses import sample_pose
from sdca_models.data.synthetic.preview import preview
from sdca_models.data.synthetic.render import SynthImage, draw_people, render_image
from sdca_models.data.synthetic.scene import Ground, Scene, SceneObjects, Wall, sample_scene
from sdca_models.data.synthetic.writer import generate_dataset

__all__ = [
    "PRESETS",
    "BodyParts",
    "Ground",
    "People",
    "Scene",
    "SceneObjects",
    "SynthConfig",
    "SynthImage",
    "Wall",
    "body_parts",
    "draw_people",
    "ellipsoid_conics",
    "generate_dataset",
    "generate_scene",
    "make_camera",
    "preview",
    "projection_matrix",
    "render_background",
    "render_image",
    "sample_people",
    "sample_pose",
    "sample_scene",
    "scene_arrays",
    "scene_stats",
    "with_overrides",
]

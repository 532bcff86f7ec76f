"""sdca_geom: the differentiable geometry of single-camera social distancing assessment.

Camera height and pitch (+ intrinsics) → image-from-world homography ``_I H_W`` → world-from-BEV
``_W T_B`` → image-from-BEV ``_I H_B`` (BEV-Net, ICCV 2021, §3.3 and supplement A), the BEV scale,
point maps between the frames, and (in later modules) the BEV warp of feature maps, heatmaps, risk maps
and the SDCA metrics. Batched, dtype/device preserving, differentiable; imports only torch, kornia and
numpy. Conventions: ``docs/geometry.md``.
"""

from ._checks import PITCH_MAX, PITCH_MIN, checks, checks_mode, set_checks
from .calibration import (
    CALIBRATION_FORMAT,
    HEAD_CENTRE_HEIGHT_M,
    HEAD_TOP_HEIGHT_M,
    Calibration,
    calibrate_ground_points,
    calibrate_head_feet,
    calibrate_head_feet_batch,
    predict_heads,
)
from .camera import CITYUHK_FOV_DEG, GroundCamera, focal_from_fov
from .heatmaps import BEVPoints, bev_points, heatmap_peaks, render_bev_map, render_heatmap
from .homography import (
    bev_center,
    bev_from_image,
    bev_from_world,
    bev_scale,
    image_from_bev,
    image_from_bev_jacobian,
    image_from_world,
    world_from_bev,
    world_from_image,
)
from .metrics import SDCAAccumulator, chamfer_distance, evaluate_sdca, mask_iou
from .points import bev_to_image, bev_to_world, image_to_bev, image_to_world, world_to_bev, world_to_image
from .risk import global_risk, individual_risk, risk_map, risk_mask, violating_pairs
from .uncertainty import ground_distance_sd, pairwise_distance_sd, probability_closer
from .warp import (
    HEAD_PLANE_HEIGHTS,
    HEIGHT_MIN,
    BEVTransform,
    BEVWarpPlan,
    GroupBEVTransform,
    bev_roi_mask,
    bev_warp,
    bev_warp_plan,
    image_warp,
    release_workspaces,
    warp_homography,
)

__version__ = "0.1.0"

__all__ = [
    "CALIBRATION_FORMAT",
    "CITYUHK_FOV_DEG",
    "HEAD_CENTRE_HEIGHT_M",
    "HEAD_PLANE_HEIGHTS",
    "HEAD_TOP_HEIGHT_M",
    "HEIGHT_MIN",
    "PITCH_MAX",
    "PITCH_MIN",
    "BEVPoints",
    "BEVTransform",
    "BEVWarpPlan",
    "Calibration",
    "GroundCamera",
    "GroupBEVTransform",
    "SDCAAccumulator",
    "bev_center",
    "bev_from_image",
    "bev_from_world",
    "bev_points",
    "bev_roi_mask",
    "bev_scale",
    "bev_to_image",
    "bev_to_world",
    "bev_warp",
    "bev_warp_plan",
    "calibrate_ground_points",
    "calibrate_head_feet",
    "calibrate_head_feet_batch",
    "chamfer_distance",
    "checks",
    "checks_mode",
    "evaluate_sdca",
    "focal_from_fov",
    "global_risk",
    "ground_distance_sd",
    "heatmap_peaks",
    "image_from_bev",
    "image_from_bev_jacobian",
    "image_from_world",
    "image_to_bev",
    "image_to_world",
    "image_warp",
    "individual_risk",
    "mask_iou",
    "pairwise_distance_sd",
    "predict_heads",
    "probability_closer",
    "release_workspaces",
    "render_bev_map",
    "render_heatmap",
    "risk_map",
    "risk_mask",
    "set_checks",
    "violating_pairs",
    "warp_homography",
    "world_from_bev",
    "world_from_image",
    "world_to_bev",
    "world_to_image",
]

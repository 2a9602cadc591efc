"""The synthetic world: a procedural town written in genuine nuScenes format.

It is a test and demo world, not evidence about real roads: numbers measured on it say that the
pipeline runs end to end, not how bev2pr performs on nuScenes.
"""

from bev2pr.utils.lazy import lazy_exports

_EXPORTS = {
    "condition_counts": "drive",
    "plan_scenes": "drive",
    "WorldConfig": "config",
    "KittiLayoutConfig": "config",
    "generate_kitti_layout": "kitti_format",
    "generate_world": "generate",
    "render_preview": "generate",
    "LOCATIONS": "config",
    "scaled_intrinsics": "nuscenes_format",
    "Camera": "render",
    "Renderer": "render",
    "Town": "world",
    "build_town": "world",
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)

__all__ = [
    "LOCATIONS",
    "Camera",
    "KittiLayoutConfig",
    "Renderer",
    "Town",
    "WorldConfig",
    "build_town",
    "condition_counts",
    "generate_kitti_layout",
    "generate_world",
    "plan_scenes",
    "render_preview",
    "scaled_intrinsics",
]

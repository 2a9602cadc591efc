"""The synthetic world: a procedural town written in genuine nuScenes format.

It is a test and demo world, not evidence about real roads: numbers measured on it say that the
pipeline runs end to end, not how bev2pr performs on nuScenes.
"""
from bev2pr.synth.drive import condition_counts, plan_scenes
from bev2pr.synth.generate import WorldConfig, generate_world, render_preview
from bev2pr.synth.nuscenes_format import LOCATIONS, scaled_intrinsics
from bev2pr.synth.render import Camera, Renderer
from bev2pr.synth.world import Town, build_town

__all__ = [
    "LOCATIONS",
    "Camera",
    "Renderer",
    "Town",
    "WorldConfig",
    "build_town",
    "condition_counts",
    "generate_world",
    "plan_scenes",
    "render_preview",
    "scaled_intrinsics",
]

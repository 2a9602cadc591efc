"""The synthetic world's options (:class:`WorldConfig`), light enough for the CLI's parser to read its defaults."""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from bev2pr.errors import Bev2prError

#: The four map names nuscenes-devkit's ``NuScenesMap`` accepts.
LOCATIONS = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport")
MAX_IMAGE_SIDE = 4096
MAX_IMAGES = 500_000  # 15× the CAM_FRONT keyframes of nuScenes; more would not fit the job list in memory
VERSION_NAME = re.compile(r"[A-Za-z0-9._-]+")
RESERVED_FOLDERS = ("maps", "samples", "sweeps")  # the dataroot's other folders
#: The cameras a town can be rendered with: nuScenes' CAM_FRONT, or KITTI's image_2 (level, 1.65 m high).
CAMERAS = ("nuscenes", "kitti")


@dataclass(frozen=True)
class WorldConfig:
    """Options of :func:`generate_world` (all have the CLI's defaults)."""

    scenes: int = 24
    seed: int = 0
    image_size: tuple[int, int] = (800, 450)  # width, height
    location: str = "boston-seaport"
    version: str = "v1.0-trainval"
    grid: tuple[int, int] = (4, 3)  # column streets, row streets
    frames_per_scene: int = 40
    camera: str = "nuscenes"  # CAMERAS: whose intrinsics and mount (KITTI's: use image_size 1241x376)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first invalid field and what would be valid."""
        if self.location not in LOCATIONS:
            raise Bev2prError(f"unknown location {self.location!r}; nuScenes maps are: {', '.join(LOCATIONS)}")
        if self.camera not in CAMERAS:
            raise Bev2prError(f"unknown camera {self.camera!r}; valid: {', '.join(CAMERAS)}")
        for name in ("scenes", "seed", "frames_per_scene"):
            if not _is_int(getattr(self, name)):
                raise Bev2prError(f"{name} must be an integer, got {getattr(self, name)!r}")
        if not (len(self.image_size) == 2 and all(_is_int(v) for v in self.image_size)):
            raise Bev2prError(f"image_size must be (width, height) in pixels, got {self.image_size!r}")
        w, h = self.image_size
        if w < 64 or h < 36 or w > MAX_IMAGE_SIDE or h > MAX_IMAGE_SIDE:
            raise Bev2prError(f"image size {w}x{h} is out of range; use 64x36 up to {MAX_IMAGE_SIDE}x{MAX_IMAGE_SIDE} "
                              f"(WIDTHxHEIGHT; nuScenes is 1600x900)")
        if self.scenes < 1:
            raise Bev2prError(f"scenes must be ≥ 1, got {self.scenes}")
        if self.seed < 0:
            raise Bev2prError(f"seed must be ≥ 0, got {self.seed}")
        if self.frames_per_scene < 2:
            raise Bev2prError(f"frames_per_scene must be ≥ 2, got {self.frames_per_scene}")
        if self.scenes * self.frames_per_scene > MAX_IMAGES:
            raise Bev2prError(f"{self.scenes} scenes × {self.frames_per_scene} frames = "
                              f"{self.scenes * self.frames_per_scene:,} images is more than {MAX_IMAGES:,}; ask for "
                              f"fewer scenes or frames")
        if not (len(self.grid) == 2 and all(_is_int(v) and v >= 2 for v in self.grid)):
            raise Bev2prError(f"grid must be two integers ≥ 2 (column and row streets), got {self.grid!r}")
        if not VERSION_NAME.fullmatch(self.version) or self.version in (".", "..", *RESERVED_FOLDERS):
            raise Bev2prError(f"version {self.version!r} is not a table folder name; use letters, digits, '.', '_' "
                              f"and '-' (e.g. v1.0-trainval), not {', '.join(RESERVED_FOLDERS)}")


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)

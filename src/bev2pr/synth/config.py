"""The synthetic world's options (:class:`WorldConfig`, :class:`KittiLayoutConfig`), light enough for the CLI's parser
to read its defaults."""
from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from bev2pr.errors import Bev2prError
from bev2pr.protocol import BEVPLACE_SPLIT_POINTS, CONDITIONS, KITTI_SEQUENCE_FRAMES, TABLE6_SEQUENCES

#: The four map names nuscenes-devkit's ``NuScenesMap`` accepts.
LOCATIONS = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport")
MAX_IMAGE_SIDE = 4096
MAX_IMAGES = 500_000  # 15× the CAM_FRONT keyframes of nuScenes; more would not fit the job list in memory
VERSION_NAME = re.compile(r"[A-Za-z0-9._-]+")
RESERVED_FOLDERS = ("maps", "samples", "sweeps")  # the dataroot's other folders
#: The cameras a town can be rendered with: nuScenes' CAM_FRONT, or KITTI's image_2 (level, 1.65 m high).
CAMERAS = ("nuscenes", "kitti")
KITTI00_IMAGE_SIZE = (1241, 376)  # KITTI Odometry's sequences 00–02
#: Scenes that an asked condition needs: one each for train, the validation carve and test (``bev2pr index``'s
#: test_fraction 0.3 and the datamodules' val_fraction 0.15 take one of three).
SCENES_PER_ASKED_CONDITION = 3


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
    #: The condition mix (:func:`parse_conditions`): ``None`` is Table 2's (:func:`~bev2pr.synth.drive.
    #: condition_counts`); floats are shares summing to 1, integers scene counts adding up to ``scenes``; unnamed
    #: conditions get none.
    conditions: Mapping[str, float | int] | None = None

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first invalid field and what would be valid."""
        _check_location(self.location)
        if self.camera not in CAMERAS:
            raise Bev2prError(f"unknown camera {self.camera!r}; valid: {', '.join(CAMERAS)}")
        for name in ("scenes", "seed", "frames_per_scene"):
            if not _is_int(getattr(self, name)):
                raise Bev2prError(f"{name} must be an integer, got {getattr(self, name)!r}")
        _check_image_size(self.image_size, 36, "nuScenes is 1600x900")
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
        _check_grid(self.grid)
        if self.conditions is not None:
            check_conditions(self.conditions, self.scenes)
        if not VERSION_NAME.fullmatch(self.version) or self.version in (".", "..", *RESERVED_FOLDERS):
            raise Bev2prError(f"version {self.version!r} is not a table folder name; use letters, digits, '.', '_' "
                              f"and '-' (e.g. v1.0-trainval), not {', '.join(RESERVED_FOLDERS)}")


def parse_conditions(text: str) -> dict[str, float | int]:
    """``"day=0.4,night=0.6"`` (shares) or ``"day=12,night=6"`` (scene counts) → ``{"day": 0.4, "night": 0.6}``.

    A value written with a point or an exponent is a share (float), one without is a count (int). Only the form
    is checked here; :func:`check_conditions` checks the values against the number of scenes.
    """
    mix: dict[str, float | int] = {}
    for item in str(text).split(","):
        name, sep, value = item.strip().partition("=")
        name, value = name.strip(), value.strip()
        if not sep or not name or not value:
            raise Bev2prError(f"--conditions takes NAME=VALUE pairs joined by commas, e.g. day=0.5,night=0.5 "
                              f"(shares) or day=12,night=6 (scene counts), got {item.strip()!r}")
        _check_condition_name(name)
        if name in mix:
            raise Bev2prError(f"--conditions names {name} twice")
        try:
            mix[name] = int(value) if re.fullmatch(r"[+-]?\d+", value) else float(value)
        except ValueError:
            raise Bev2prError(f"--conditions {name}={value}: not a number; give a share such as {name}=0.25 or a "
                              f"scene count such as {name}=6") from None
    return mix


def _check_condition_name(name: str) -> None:
    if name not in CONDITIONS:
        raise Bev2prError(f"unknown condition {name!r} in --conditions; valid: {', '.join(CONDITIONS)}")


def check_conditions(mix: Mapping[str, float | int], scenes: int) -> None:
    """Raise :class:`~bev2pr.errors.Bev2prError` unless ``mix`` is a valid condition mix for ``scenes`` scenes.

    Valid: known names; numbers ≥ 0; all shares (floats summing to 1) or all counts (integers adding up to
    ``scenes``); and every asked condition (one above 0) with :data:`SCENES_PER_ASKED_CONDITION` scenes, one
    each for train, the validation carve and test.
    """
    if not isinstance(mix, Mapping) or not mix:
        raise Bev2prError(f"conditions must map condition names ({', '.join(CONDITIONS)}) to shares or scene "
                          f"counts, got {mix!r}")
    for name, v in mix.items():
        _check_condition_name(name)
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
            raise Bev2prError(f"--conditions {name}={v!r}: not a finite number")
        if v < 0:
            raise Bev2prError(f"--conditions {name}={v}: a share or a scene count is ≥ 0")
    shares = {n: v for n, v in mix.items() if not _is_int(v)}
    counts = {n: v for n, v in mix.items() if _is_int(v) and v != 0}
    if shares and counts:
        raise Bev2prError(f"--conditions mixes shares ({', '.join(f'{n}={v}' for n, v in shares.items())}) and "
                          f"scene counts ({', '.join(f'{n}={v}' for n, v in counts.items())}); give every value as "
                          f"a share (with a point, summing to 1) or every one as a count (adding up to --scenes)")
    asked = [n for n, v in mix.items() if v > 0]
    if not asked:
        raise Bev2prError("--conditions asks for no scene: give at least one condition a share or a count above 0")
    need = SCENES_PER_ASKED_CONDITION
    if shares:
        total = math.fsum(float(v) for v in mix.values())
        if abs(total - 1.0) > 1e-6:
            given = ", ".join(f"{n}={v}" for n, v in mix.items())
            raise Bev2prError(f"--conditions shares sum to {total:g}, not 1 ({given})")
        if scenes < need * len(asked):
            raise Bev2prError(f"--conditions asks for {len(asked)} conditions ({', '.join(asked)}): that needs at "
                              f"least {need * len(asked)} scenes ({need} of each: train, the validation carve and "
                              f"test), not --scenes {scenes}")
        return
    total = sum(int(v) for v in mix.values())
    if total != scenes:
        raise Bev2prError(f"--conditions counts add up to {total} scenes, not --scenes {scenes}; give --scenes "
                          f"{total} or change the counts")
    few = [f"{n}={v}" for n, v in mix.items() if 0 < v < need]
    if few:
        raise Bev2prError(f"--conditions {', '.join(few)}: an asked condition needs at least {need} scenes (train, "
                          f"the validation carve and test); give it {need} or more, or 0")


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def is_count_mix(mix: Mapping[str, float | int]) -> bool:
    """Whether a condition mix gives scene counts (every value an integer), not shares."""
    return all(_is_int(v) for v in mix.values())


def _check_location(location: str) -> None:
    if location not in LOCATIONS:
        raise Bev2prError(f"unknown location {location!r}; nuScenes maps are: {', '.join(LOCATIONS)}")


def _check_image_size(size, min_height: int, reference: str) -> None:
    """(width, height) integers from 64 × ``min_height`` up to :data:`MAX_IMAGE_SIDE`; ``reference``: a real size."""
    if not (len(size) == 2 and all(_is_int(v) for v in size)):
        raise Bev2prError(f"image_size must be (width, height) in pixels, got {size!r}")
    w, h = size
    if w < 64 or h < min_height or w > MAX_IMAGE_SIDE or h > MAX_IMAGE_SIDE:
        raise Bev2prError(f"image size {w}x{h} is out of range; use 64x{min_height} up to {MAX_IMAGE_SIDE}x"
                          f"{MAX_IMAGE_SIDE} (WIDTHxHEIGHT; {reference})")


def _check_grid(grid) -> None:
    if not (len(grid) == 2 and all(_is_int(v) and v >= 2 for v in grid)):
        raise Bev2prError(f"grid must be two integers ≥ 2 (column and row streets), got {grid!r}")


@dataclass(frozen=True)
class KittiLayoutConfig:
    """Options of :func:`bev2pr.synth.kitti_format.generate_kitti_layout` (the CLI's defaults).

    ``sequences``: the sequence names (two digits). ``frames`` and ``split_points``: per sequence, its frames and
    its first query frame; given entries replace the defaults, KITTI's own frame counts
    (:data:`~bev2pr.protocol.KITTI_SEQUENCE_FRAMES`) and BEVPlace's split points. ``seed`` and ``location``: the
    town (the default town is seed 0 in boston-seaport, so these drives are in another world). ``grid``: its
    column and row streets. ``pitch_deg``: the camera pitched down by that much (the level camera that KITTI's
    reader assumes is 0). ``image_size``: width, height.
    """

    seed: int = 1
    location: str = "singapore-onenorth"
    image_size: tuple[int, int] = KITTI00_IMAGE_SIZE
    sequences: tuple[str, ...] = TABLE6_SEQUENCES
    frames: Mapping[str, int] = field(default_factory=dict)
    split_points: Mapping[str, int] = field(default_factory=dict)
    grid: tuple[int, int] = (5, 4)
    pitch_deg: float = 0.0

    def frame_count(self, name: str) -> int:
        """Frames of sequence ``name``."""
        return int(self.frames.get(name, KITTI_SEQUENCE_FRAMES.get(name, 0)))

    def split_point(self, name: str) -> int:
        """First query frame of sequence ``name``."""
        return int(self.split_points.get(name, BEVPLACE_SPLIT_POINTS.get(name, 0)))

    def validate(self) -> None:
        """Raise :class:`~bev2pr.errors.Bev2prError` naming the first invalid field and what would be valid."""
        _check_location(self.location)
        if not _is_int(self.seed) or self.seed < 0:
            raise Bev2prError(f"seed must be an integer ≥ 0, got {self.seed!r}")
        _check_image_size(self.image_size, 20, "KITTI's is 1241x376")
        _check_grid(self.grid)
        if isinstance(self.pitch_deg, bool) or not isinstance(self.pitch_deg, (int, float)) \
                or not -30 <= self.pitch_deg <= 30:
            raise Bev2prError(f"pitch_deg must be a number of degrees from -30 to 30 (down > 0), got "
                              f"{self.pitch_deg!r}")
        names = [str(s) for s in self.sequences]
        if not names or len(set(names)) != len(names) or not all(len(s) == 2 and s.isdigit() for s in names):
            raise Bev2prError(f"sequences must be distinct two-digit names such as 00 or 05, got "
                              f"{list(self.sequences)}")
        for which, given in (("frames", self.frames), ("split_points", self.split_points)):
            unknown = sorted(set(given) - set(names))
            if unknown:
                raise Bev2prError(f"{which} names sequences that are not written: {', '.join(unknown)} (sequences: "
                                  f"{', '.join(names)})")
        for s in names:
            n, split = self.frame_count(s), self.split_point(s)
            if not _is_int(n) or not _is_int(split) or split < 1 or n <= split:
                raise Bev2prError(f"sequence {s}: {n} frames and split point {split} leave no query; give frames "
                                  f"{s}:N and split_points {s}:M with 1 ≤ M < N (KITTI's own: "
                                  f"{KITTI_SEQUENCE_FRAMES.get(s, '?')} frames, BEVPlace's split "
                                  f"{BEVPLACE_SPLIT_POINTS.get(s, '?')}; sequences outside Table 6 need both)")
        total = sum(self.frame_count(s) for s in names)
        if total > MAX_IMAGES:
            raise Bev2prError(f"{total:,} frames is more than {MAX_IMAGES:,}; ask for fewer")


def parse_sequence_values(values: Sequence[str], what: str) -> dict[str, int]:
    """``["00:3200", "6:700"]`` → ``{"00": 3200, "06": 700}`` (the CLI's ``--frames`` / ``--split-points``)."""
    out = {}
    for v in values:
        name, sep, number = str(v).partition(":")
        if not sep or not name.strip().isdigit() or not number.strip().isdigit():
            raise Bev2prError(f"{what} takes SEQUENCE:N pairs such as 00:3200, got {v!r}")
        out[f"{int(name):02d}"] = int(number)
    return out

"""The synthetic world in the KITTI Odometry layout: long day drives that come back over their own path.

``bev2pr synth --format kitti --out DIR`` writes, as the KITTI Odometry downloads ("color", "calibration",
"ground truth poses") lay them out under one folder::

    DIR/sequences/NN/image_2/000000.png …   the left colour camera, 1241×376 by default
    DIR/sequences/NN/calib.txt              P0: … P3: (rectified 3×4 projections) and Tr: (velodyne → camera 0)
    DIR/sequences/NN/times.txt              one time stamp per frame, s (10 Hz)
    DIR/poses/NN.txt                        camera 0's pose per frame: 12 numbers, row-major 3×4

The camera is KITTI's: the calibration of sequence 00 (:data:`KITTI00_CALIB`, so image_2's focal length and
principal point are ``P2``'s), scaled to the image size, camera 0 level (optical axis horizontal) and
:data:`~bev2pr.protocol.KITTI_CAMERA_HEIGHT_M` above the road, pitched down by ``pitch_deg`` if asked; daytime.
``poses/NN.txt`` maps camera 0's frame at frame ``i`` (x right, y down, z forward) into its frame at frame 0, as
KITTI's ground truth does; image_2 sits where ``P2`` says (about 6 cm to the left of camera 0).

Each sequence is one drive (:func:`~bev2pr.synth.drive.plan_revisiting_route`) through one town of ``seed``: a
random tour for the database frames, then, from its split point on (BEVPlace's by default,
:data:`~bev2pr.protocol.BEVPLACE_SPLIT_POINTS`), the way back onto its first stretch and that stretch again, the
same way round, in the other lane where there are two: the queries have positives, as KITTI 00's revisits do.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bev2pr.protocol import KITTI_CAMERA_HEIGHT_M
from bev2pr.synth.batch import check_workers, render_jobs
from bev2pr.synth.config import KITTI00_IMAGE_SIZE, KittiLayoutConfig
from bev2pr.synth.drive import plan_revisiting_route
from bev2pr.synth.nuscenes_format import camera_mount_rotation, yaw_rotation
from bev2pr.synth.render import Camera, Renderer
from bev2pr.synth.world import build_town
from bev2pr.utils.io import atomic_output_dir, write_text_atomic
from bev2pr.utils.progress import stage_line

#: KITTI Odometry's calib.txt of sequences 00–02 (1241×376), the numbers of the download.
KITTI00_CALIB: dict[str, tuple[float, ...]] = {
    "P0": (7.188560e+02, 0.0, 6.071928e+02, 0.0, 0.0, 7.188560e+02, 1.852157e+02, 0.0, 0.0, 0.0, 1.0, 0.0),
    "P1": (7.188560e+02, 0.0, 6.071928e+02, -3.861448e+02, 0.0, 7.188560e+02, 1.852157e+02, 0.0, 0.0, 0.0, 1.0,
           0.0),
    "P2": (7.188560e+02, 0.0, 6.071928e+02, 4.538225e+01, 0.0, 7.188560e+02, 1.852157e+02, -1.130887e-01, 0.0, 0.0,
           1.0, 3.779761e-03),
    "P3": (7.188560e+02, 0.0, 6.071928e+02, -3.372877e+02, 0.0, 7.188560e+02, 1.852157e+02, 2.369057e+00, 0.0, 0.0,
           1.0, 4.915215e-03),
    "Tr": (4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02,
           -7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02,
           9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01),
}
FRAME_DT_S = 0.1  # KITTI Odometry's 10 Hz
SPEED_RANGE_MS = (6.0, 9.0)  # a sequence's mean speed: KITTI's residential drives run at 20–35 km/h
KITTI_FORMAT = 1  # the output marker's "format" of a KITTI layout


def kitti_projections(width: int, height: int) -> dict[str, np.ndarray]:
    """``P0``–``P3`` of :data:`KITTI00_CALIB` as ``(3, 4)`` arrays for images of ``width × height``: rows 0 and 1
    scaled by the image's width and height ratios to 1241×376 (the focal lengths, principal point and ``K t``)."""
    scale = np.array([[width / KITTI00_IMAGE_SIZE[0]], [height / KITTI00_IMAGE_SIZE[1]], [1.0]])
    return {k: np.asarray(KITTI00_CALIB[k]).reshape(3, 4) * scale for k in ("P0", "P1", "P2", "P3")}


def kitti_intrinsics(width: int, height: int) -> np.ndarray:
    """``(3, 3)`` K of KITTI 00's image_2 (``P2``'s left 3×3) for images of ``width × height``."""
    return kitti_projections(width, height)["P2"][:, :3].copy()


@dataclass
class KittiDrive:
    """One synthetic sequence: where camera 0 and image_2 are at every frame.

    Attributes:
        name: the sequence name.
        split: its first query frame.
        cam0: ``(N, 3)`` camera 0's centre per frame, global frame (m, z up).
        rotation: ``(N, 3, 3)`` global ← camera (OpenCV axes) per frame, the same for both cameras (rectified).
        image2: ``(N, 3)`` image_2's centre per frame, global.
        heading: ``(N, 2)`` the car's unit heading, global xy.
    """

    name: str
    split: int
    cam0: np.ndarray
    rotation: np.ndarray
    image2: np.ndarray
    heading: np.ndarray

    def poses(self) -> np.ndarray:
        """``(N, 3, 4)`` KITTI poses: camera 0's frame at frame ``i`` → its frame at frame 0."""
        r0 = self.rotation[0]
        rot = np.einsum("ji,njk->nik", r0, self.rotation)
        return np.concatenate([rot, ((self.cam0 - self.cam0[0]) @ r0)[..., None]], axis=2)


def plan_kitti_drives(config: KittiLayoutConfig, town) -> list[KittiDrive]:
    """Every sequence's :class:`KittiDrive` in ``town`` (from ``config``'s seed, sequence by sequence)."""
    drive_left = config.location.startswith("singapore")
    p2 = kitti_projections(*config.image_size)["P2"]
    centre2 = -np.linalg.solve(p2[:, :3], p2[:, 3])  # image_2's centre in camera 0's frame
    mount = camera_mount_rotation(pitch_down_deg=float(config.pitch_deg))
    drives = []
    for name in config.sequences:
        rng = np.random.default_rng([config.seed, 31, int(name)])
        n, split = config.frame_count(name), config.split_point(name)
        speed = float(rng.uniform(*SPEED_RANGE_MS))
        t = np.arange(n) * FRAME_DT_S
        wobble = 1.0 + 0.15 * np.sin(2 * np.pi * t / rng.uniform(20, 40) + rng.uniform(0, 2 * np.pi))
        s = np.concatenate([[0.0], np.cumsum(speed * wobble[:-1] * FRAME_DT_S)]) + 5.0
        route = plan_revisiting_route(town, rng, float(s[split]) + 20.0, float(s[-1]) + 5.0, drive_left)
        xy, heading = route.at(s)
        rotation = np.stack([yaw_rotation(h) @ mount for h in heading])
        cam0 = np.column_stack([xy, np.full(n, KITTI_CAMERA_HEIGHT_M)])
        drives.append(KittiDrive(name, split, cam0, rotation, cam0 + rotation @ centre2, heading))
    return drives


def _calib_text(width: int, height: int) -> str:
    p = kitti_projections(width, height)
    lines = [f"{k}: " + " ".join(f"{v:.12e}" for v in p[k].ravel()) for k in ("P0", "P1", "P2", "P3")]
    return "\n".join(lines + ["Tr: " + " ".join(f"{v:.12e}" for v in KITTI00_CALIB["Tr"])]) + "\n"


def generate_kitti_layout(out: str | os.PathLike, config: KittiLayoutConfig = KittiLayoutConfig(),
                          overwrite: bool = False, workers: int | None = None, progress: bool = True) -> Path:
    """Write the synthetic town's drives at ``out`` in the KITTI Odometry layout (module doc); atomically, as
    :func:`~bev2pr.synth.generate_world` writes a town (an existing ``out`` only with ``overwrite``, and only an
    earlier ``bev2pr synth`` output). :class:`bev2pr.data.kitti.KITTIOdometryDataModule` reads it unchanged.

    Returns the folder's path.
    """
    config.validate()
    check_workers(workers)
    with atomic_output_dir(out, "synth", overwrite, meta={"layout": "kitti", "format": KITTI_FORMAT}) as tmp:
        if progress:
            stage_line(f"bev2pr synth: planning {len(config.sequences)} KITTI drives through the town of "
                       f"{config.location} (seed {config.seed})")
        town = build_town(config.seed, *config.grid, drive_left=config.location.startswith("singapore"))
        drives = plan_kitti_drives(config, town)
        W, H = config.image_size
        K = kitti_intrinsics(W, H)
        (tmp / "poses").mkdir()
        jobs = []
        for d in drives:
            folder = tmp / "sequences" / d.name
            (folder / "image_2").mkdir(parents=True)
            write_text_atomic(folder / "calib.txt", _calib_text(W, H))
            write_text_atomic(folder / "times.txt", "".join(f"{i * FRAME_DT_S:e}\n" for i in range(len(d.cam0))))
            write_text_atomic(tmp / "poses" / f"{d.name}.txt",
                              "".join(" ".join(f"{v:e}" for v in p.ravel()) + "\n" for p in d.poses()))
            for i in range(len(d.cam0)):
                cam = Camera(K=K, R=d.rotation[i], t=d.image2[i], width=W, height=H)
                jobs.append((str(folder / "image_2" / f"{i:06d}.png"), cam, "day",
                             config.seed * 1_000_003 + int(d.name) * 100_000 + i, d.heading[i]))
        render_jobs(Renderer(town), jobs, workers, progress)
    return Path(out).absolute()

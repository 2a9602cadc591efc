"""``generate_world``: the whole synthetic dataroot, written atomically, and ``render_preview``."""
from __future__ import annotations

import os
from datetime import datetime, timedelta, timezone
from pathlib import Path

import cv2
import numpy as np

from bev2pr.errors import Bev2prError
from bev2pr.protocol import CONDITIONS, KITTI_CAMERA_HEIGHT_M, NUSCENES_TABLES, SYNTH_FORMAT
from bev2pr.synth.batch import check_workers, render_jobs
from bev2pr.synth.config import (
    MAX_IMAGE_SIDE,
    WorldConfig,
    _is_int,
)
from bev2pr.synth.drive import KEYFRAME_DT_US, ScenePlan, plan_scenes
from bev2pr.synth.ground import GROUND_RES
from bev2pr.synth.kitti_format import kitti_intrinsics
from bev2pr.synth.nuscenes_format import (
    CAM_MOUNT,
    NUSCENES_MAP_TOKENS,
    TokenFactory,
    basemap_png,
    camera_mount_rotation,
    map_expansion,
    map_png,
    quat,
    scaled_intrinsics,
    write_json,
    yaw_rotation,
)
from bev2pr.synth.render import Camera, Renderer
from bev2pr.synth.world import Town, build_town
from bev2pr.utils.io import atomic_output_dir, check_writable_parent, write_image_atomic
from bev2pr.utils.progress import stage_line

SCENES_PER_LOG = 4


def camera_for(ego_xy: np.ndarray, heading: np.ndarray, mount_R: np.ndarray, mount_t: np.ndarray,
               K: np.ndarray, size: tuple[int, int]) -> Camera:
    """Global camera of an ego pose (xy, heading) and a mount (ego ← camera rotation, translation)."""
    R_ego = yaw_rotation(heading)
    p_ego = np.array([ego_xy[0], ego_xy[1], 0.0])
    return Camera(K=K, R=R_ego @ mount_R, t=p_ego + R_ego @ mount_t, width=size[0], height=size[1])


def _log_mount(tok_rng: np.random.Generator, camera: str = "nuscenes") -> tuple[np.ndarray, np.ndarray]:
    """A log's camera mount (ego ← camera rotation, translation): nuScenes' CAM_FRONT with a little jitter, or
    KITTI's camera, level and 1.65 m high (drawn all the same, so that the rest of the town stays the same)."""
    t = CAM_MOUNT + tok_rng.normal(0, [0.02, 0.01, 0.015])
    R = camera_mount_rotation(pitch_down_deg=float(tok_rng.uniform(0.5, 2.0)),
                              yaw_deg=float(tok_rng.normal(0, 0.3)), roll_deg=float(tok_rng.normal(0, 0.2)))
    if camera == "kitti":
        return camera_mount_rotation(0.0), np.array([t[0], t[1], KITTI_CAMERA_HEIGHT_M])
    return R, t


def generate_world(out: str | os.PathLike, config: WorldConfig = WorldConfig(), overwrite: bool = False,
                   workers: int | None = None, progress: bool = True) -> Path:
    """Generate the synthetic town as a nuScenes dataroot at ``out``.

    The dataroot holds ``<version>/*.json`` (all 13 tables), ``maps/<token>.png`` (the semantic prior, under
    nuScenes' own map token of the location), ``maps/basemap/<location>.png``, ``maps/expansion/<location>.json``
    and ``samples/CAM_FRONT/*.jpg``, and loads unchanged with ``nuscenes.nuscenes.NuScenes(version, dataroot)``,
    ``NuScenesMap(dataroot, location)`` and ``BitMap(dataroot, location, 'semantic_prior' | 'basemap')``.
    It is written into a hidden sibling folder and renamed into place when complete
    (:func:`bev2pr.utils.io.atomic_output_dir`): an existing ``out`` is replaced only with
    ``overwrite`` and only if it is an earlier ``bev2pr synth`` output; an interrupted run leaves
    nothing behind.

    Returns the dataroot path.

    Raises:
        ValueError: an invalid ``config`` or ``workers``.
        bev2pr.utils.io.OutputExistsError: ``out`` may not be written (the message says why).
    """
    config.validate()
    check_workers(workers)
    with atomic_output_dir(out, "synth", overwrite, meta={"format": SYNTH_FORMAT}) as tmp:
        _write(tmp, config, workers, progress)
    return Path(out).absolute()


def _town_and_drives(cfg: WorldConfig) -> tuple[Town, list[ScenePlan], bool]:
    """The town of a config, its scene drives, and whether it drives on the left (Singapore)."""
    # Singapore drives on the left, Boston on the right: the lanes' direction of travel and the ego's drives both
    # keep to that side, so the ego drives along its lanes.
    drive_left = cfg.location.startswith("singapore")
    town = build_town(cfg.seed, *cfg.grid, drive_left=drive_left)
    return town, plan_scenes(town, cfg.scenes, cfg.seed, drive_left=drive_left, frames=cfg.frames_per_scene,
                             conditions=cfg.conditions), drive_left


def _write(root: Path, cfg: WorldConfig, workers: int | None, progress: bool) -> None:
    if progress:
        stage_line(f"bev2pr synth: planning the town of {cfg.location} and its {cfg.scenes} scenes (seed {cfg.seed})")
    town, plans, drive_left = _town_and_drives(cfg)
    tok = TokenFactory(cfg.seed)
    W, H = cfg.image_size
    K = kitti_intrinsics(W, H) if cfg.camera == "kitti" else scaled_intrinsics(W, H)
    tables: dict[str, list[dict]] = {name: [] for name in NUSCENES_TABLES}
    sensor_token = tok("sensor", "CAM_FRONT")
    tables["sensor"].append({"token": sensor_token, "channel": "CAM_FRONT", "modality": "camera"})
    tz = timezone(timedelta(hours=8 if drive_left else -4))
    rng = np.random.default_rng(cfg.seed + 202)
    jobs = []
    (root / "samples" / "CAM_FRONT").mkdir(parents=True)
    # Logs group consecutive scenes of one condition (one drive, one calibration).
    by_cond: dict[str, list[ScenePlan]] = {c: [p for p in plans if p.condition == c] for c in CONDITIONS}
    logs: list[tuple[str, list[ScenePlan]]] = []
    for c in CONDITIONS:
        group = by_cond[c]
        for k in range(0, len(group), SCENES_PER_LOG):
            logs.append((c, group[k:k + SCENES_PER_LOG]))
    for log_idx, (cond, group) in enumerate(logs):
        hour = {"day": 10, "day_rain": 14, "night": 21, "night_rain": 22}[cond]
        start = datetime(2018, 7, 2, hour, int(rng.integers(0, 50)), int(rng.integers(0, 60)), tzinfo=tz) \
            + timedelta(days=log_idx)
        logfile = f"n{15 if drive_left else 8:03d}-{start.strftime('%Y-%m-%d-%H-%M-%S%z')}"
        log_token = tok("log", log_idx)
        tables["log"].append({"token": log_token, "logfile": logfile, "vehicle": "n015" if drive_left else "n008",
                              "date_captured": start.strftime("%Y-%m-%d"), "location": cfg.location})
        mount_R, mount_t = _log_mount(rng, cfg.camera)
        cs_token = tok("calibrated_sensor", log_idx)
        tables["calibrated_sensor"].append({
            "token": cs_token, "sensor_token": sensor_token,
            "translation": [float(v) for v in mount_t], "rotation": quat(mount_R),
            "camera_intrinsic": [[float(v) for v in row] for row in K],
        })
        t_us = int(start.timestamp() * 1e6)
        for plan in group:
            scene_token = tok("scene", plan.index)
            sample_tokens = [tok("sample", plan.index, f) for f in range(len(plan.positions))]
            sd_tokens = [tok("sample_data", plan.index, f) for f in range(len(plan.positions))]
            for f, (xy, head) in enumerate(zip(plan.positions, plan.headings)):
                ts = t_us + f * KEYFRAME_DT_US
                ego_token = tok("ego_pose", plan.index, f)
                tables["ego_pose"].append({"token": ego_token, "timestamp": ts,
                                           "rotation": quat(yaw_rotation(head)),
                                           "translation": [float(xy[0]), float(xy[1]), 0.0]})
                tables["sample"].append({
                    "token": sample_tokens[f], "timestamp": ts, "scene_token": scene_token,
                    "prev": sample_tokens[f - 1] if f else "",
                    "next": sample_tokens[f + 1] if f + 1 < len(sample_tokens) else "",
                })
                filename = f"samples/CAM_FRONT/{logfile}__CAM_FRONT__{ts}.jpg"
                tables["sample_data"].append({
                    "token": sd_tokens[f], "sample_token": sample_tokens[f], "ego_pose_token": ego_token,
                    "calibrated_sensor_token": cs_token, "timestamp": ts, "fileformat": "jpg",
                    "is_key_frame": True, "height": H, "width": W, "filename": filename,
                    "prev": sd_tokens[f - 1] if f else "",
                    "next": sd_tokens[f + 1] if f + 1 < len(sd_tokens) else "",
                })
                cam = camera_for(xy, head, mount_R, mount_t, K, (W, H))
                jobs.append((str(root / filename), cam, cond, cfg.seed * 1_000_003 + plan.index * 1000 + f, head))
            tables["scene"].append({
                "token": scene_token, "log_token": log_token, "nbr_samples": len(sample_tokens),
                "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1],
                "name": f"scene-{plan.index + 1:04d}", "description": plan.description,
            })
            t_us += (len(plan.positions) + 50) * KEYFRAME_DT_US
    # Scenes in index order, like nuScenes.
    tables["scene"].sort(key=lambda r: r["name"])
    # The map: nuScenes' own token and file name for the location, the semantic prior (drivable area) and the
    # basemap (the ground at 10 px/m) as nuscenes-devkit's BitMap opens them, and the map expansion.
    if progress:
        stage_line(f"bev2pr synth: writing the {len(NUSCENES_TABLES)} nuScenes tables and the maps")
    map_token = NUSCENES_MAP_TOKENS[cfg.location]
    tables["map"].append({"token": map_token, "log_tokens": [r["token"] for r in tables["log"]],
                          "category": "semantic_prior", "filename": f"maps/{map_token}.png"})
    (root / "maps" / "expansion").mkdir(parents=True)
    (root / "maps" / "basemap").mkdir()
    prior = map_png(town)
    cv2.imwrite(str(root / "maps" / f"{map_token}.png"), prior)
    renderer = Renderer(town)
    cv2.imwrite(str(root / "maps" / "basemap" / f"{cfg.location}.png"),
                basemap_png(renderer.ground.levels[int(round(np.log2(0.1 / GROUND_RES)))], prior.shape))
    write_json(root / "maps" / "expansion" / f"{cfg.location}.json", map_expansion(town, tok))
    for name in NUSCENES_TABLES:
        write_json(root / cfg.version / f"{name}.json", tables[name])

    render_jobs(renderer, jobs, workers, progress)


def _straightest_frame(plan: ScenePlan) -> int:
    """The frame whose heading changes least over the next seconds: a view down a street."""
    ang = np.unwrap(np.arctan2(plan.headings[:, 1], plan.headings[:, 0]))
    k = min(6, len(ang) - 1)
    turn = np.abs(ang[k:] - ang[:-k]) if k else np.zeros(1)
    return int(np.argmin(turn))


def check_preview_path(out_png: str | os.PathLike, overwrite: bool = False) -> Path:
    """Raise unless ``out_png`` names a ``.png`` file that may be written (an existing one only with overwrite)."""
    out_png = Path(out_png)
    if out_png.suffix.lower() != ".png":
        raise Bev2prError(f"--preview {out_png} must name a .png file")
    if out_png.is_symlink():
        raise FileExistsError(f"--preview {out_png} is a symbolic link (to {os.readlink(out_png)}); name the file "
                              f"itself")
    if out_png.is_dir():
        raise FileExistsError(f"--preview {out_png} is a folder; name a .png file")
    if out_png.exists() and not overwrite:
        raise FileExistsError(f"--preview {out_png} already exists; pass --overwrite to replace it")
    check_writable_parent(out_png, f"--preview {out_png}")
    return out_png


def render_preview(out_png: str | os.PathLike, config: WorldConfig = WorldConfig(), scene: int = 0,
                   frame: int | None = None, width: int = 480, overwrite: bool = False) -> Path:
    """A PNG of one place under the four conditions beside the top-down map of the town.

    The place is frame ``frame`` of scene ``scene`` (default: its straightest stretch); the map shows
    every scene's drive and the camera position (red) with its view direction. An existing file is
    replaced only with ``overwrite``.
    """
    config.validate()
    out_png = check_preview_path(out_png, overwrite)
    if not _is_int(width) or not 64 <= width <= MAX_IMAGE_SIDE // 2:
        raise Bev2prError(f"preview width must be an integer from 64 to {MAX_IMAGE_SIDE // 2}, got {width!r}")
    town, plans, _ = _town_and_drives(config)
    plan = plans[scene % len(plans)]
    frame = _straightest_frame(plan) if frame is None else min(frame, len(plan.positions) - 1)
    renderer = Renderer(town)
    W, H = width, int(round(width * 9 / 16))
    K = scaled_intrinsics(W, H)
    mount_R = camera_mount_rotation(1.2)
    cam = camera_for(plan.positions[frame], plan.headings[frame], mount_R, CAM_MOUNT, K, (W, H))
    tiles = []
    for cond in CONDITIONS:
        img = renderer.render(cam, cond, seed=config.seed, heading=plan.headings[frame])[..., ::-1].copy()
        cv2.putText(img, cond.replace("_", " & "), (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2,
                    cv2.LINE_AA)
        tiles.append(img)
    grid = np.vstack([np.hstack(tiles[:2]), np.hstack(tiles[2:])])
    # Top-down map, same height as the grid.
    lvl = renderer.ground.levels[3][::-1]  # 0.4 m per pixel, north up
    res = 0.05 * 2**3
    top = lvl[..., ::-1].copy()
    for b in town.boxes:
        pts = np.round(np.column_stack([b.footprint[:, 0] / res, lvl.shape[0] - b.footprint[:, 1] / res]))
        cv2.fillPoly(top, [pts.astype(np.int32)], tuple(int(255 * c ** (1 / 2.2)) for c in b.color[::-1]))
    for p in plans:
        pts = np.column_stack([p.positions[:, 0] / res, lvl.shape[0] - p.positions[:, 1] / res])
        cv2.polylines(top, [np.round(pts).astype(np.int32)], False, (255, 200, 0), 1, cv2.LINE_AA)
    c = cam.t[:2] / res
    c = (int(c[0]), int(lvl.shape[0] - c[1]))
    h = plan.headings[frame]
    tip = (int(c[0] + 25 * h[0]), int(c[1] - 25 * h[1]))
    cv2.arrowedLine(top, c, tip, (0, 0, 255), 2, cv2.LINE_AA, tipLength=0.35)
    cv2.circle(top, c, 5, (0, 0, 255), -1)
    scale = grid.shape[0] / top.shape[0]
    top = cv2.resize(top, (int(top.shape[1] * scale), grid.shape[0]), interpolation=cv2.INTER_AREA)
    cv2.putText(top, "town (north up)", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2, cv2.LINE_AA)
    out = np.hstack([grid, top])
    write_image_atomic(out_png, out, strict=True)
    return out_png

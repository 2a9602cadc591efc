"""The synthetic town: devkit round trips, projection, determinism, conditions, revisits, bad input."""
import hashlib
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.nuscenes import NuScenes
from pyquaternion import Quaternion

from bev2pr.app.cli import main as cli_main
from bev2pr.protocol import CONDITIONS
from bev2pr.synth import (
    LOCATIONS,
    WorldConfig,
    build_town,
    condition_counts,
    generate_world,
    render_preview,
)
from bev2pr.synth.nuscenes_format import TokenFactory
from helpers import TINY


def _condition(description: str) -> str:
    d = description.lower()
    night, rain = bool(re.search(r"\bnight\b", d)), bool(re.search(r"\brain\b", d))
    return {(False, False): "day", (True, False): "night", (False, True): "day_rain", (True, True): "night_rain"}[
        (night, rain)]


def _camera(nusc: NuScenes, sd: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Global rotation (camera → global), camera position and intrinsics, straight from the tables."""
    ep = nusc.get("ego_pose", sd["ego_pose_token"])
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    R_ego = Quaternion(ep["rotation"]).rotation_matrix
    R = R_ego @ Quaternion(cs["rotation"]).rotation_matrix
    t = np.array(ep["translation"]) + R_ego @ np.array(cs["translation"])
    return R, t, np.array(cs["camera_intrinsic"])


def test_devkit_loads(tiny_root):
    nusc = NuScenes(TINY.version, str(tiny_root), verbose=False)
    assert len(nusc.scene) == TINY.scenes
    assert len(nusc.sample) == TINY.scenes * TINY.frames_per_scene
    for scene in nusc.scene:
        tokens, tok = [], scene["first_sample_token"]
        while tok:
            tokens.append(tok)
            tok = nusc.get("sample", tok)["next"]
        assert len(tokens) == scene["nbr_samples"] and tokens[-1] == scene["last_sample_token"]
    for sample in nusc.sample:
        sd = nusc.get("sample_data", sample["data"]["CAM_FRONT"])
        path = Path(nusc.get_sample_data_path(sd["token"]))
        assert path.is_file()
        h, w = cv2.imread(str(path)).shape[:2]
        assert (w, h) == (sd["width"], sd["height"]) == TINY.image_size
    log = nusc.log[0]
    assert log["location"] == TINY.location
    assert (tiny_root / nusc.get("map", log["map_token"])["filename"]).is_file()
    cs = nusc.calibrated_sensor[0]
    t = np.array(cs["translation"])
    assert abs(t[0] - 1.7) < 0.1 and abs(t[2] - 1.5) < 0.1
    K = np.array(cs["camera_intrinsic"])
    assert np.isclose(K[0, 0], 1266.417 * 480 / 1600, atol=0.01) and np.isclose(K[1, 2], 491.507 * 270 / 900, atol=0.01)


def test_map_layers_round_trip(tiny_root):
    m = NuScenesMap(str(tiny_root), TINY.location)
    assert m.version == "1.3"
    town = build_town(TINY.seed, *TINY.grid)
    tok = TokenFactory(TINY.seed)
    for layer in ["road_segment", "lane", "ped_crossing", "walkway", "road_divider", "lane_divider"]:
        ours = town.layer(layer)
        assert len(getattr(m, layer)) == len(ours) > 0, layer
        for e in ours:
            rec = m.get(layer, tok(layer, e.key))
            if layer in ("road_divider", "lane_divider"):
                geom = np.asarray(m.extract_line(rec["line_token"]).coords)
                assert np.allclose(geom, e.geom, atol=1e-3)
            else:
                poly = m.extract_polygon(rec["polygon_token"])
                assert poly.is_valid, (layer, e.key)
                assert np.allclose(np.asarray(poly.exterior.coords)[:-1], e.geom, atol=1e-3)
                assert len(poly.interiors) == len(e.holes)
            x0, y0 = e.geom.min(axis=0) - 1.0
            x1, y1 = e.geom.max(axis=0) + 1.0
            found = m.get_records_in_patch((x0, y0, x1, y1), [layer], mode="within")[layer]
            assert rec["token"] in found, (layer, e.key)
    # Drivable area is the union of the road segments (blocks are holes).
    da = m.drivable_area[0]
    area = sum(m.extract_polygon(p).area for p in da["polygon_tokens"])
    seg_area = sum(m.extract_polygon(r["polygon_token"]).area for r in m.road_segment)
    assert area == pytest.approx(seg_area, rel=0.01)
    # Crossings reference real road segments; get_map_mask runs on every rendered layer.
    assert {r["road_segment_token"] for r in m.ped_crossing} <= {r["token"] for r in m.road_segment}
    x, y = town.warp(np.array([town.xs[1], town.ys[1]]))
    mask = m.get_map_mask((x, y, 60, 60), 0.0, ["road_segment", "lane", "ped_crossing", "lane_divider"], (240, 240))
    assert mask.shape == (4, 240, 240) and mask[0].mean() > 0.1 and mask[3].sum() > 0


def test_projection_matches_rendered_markings(tiny_root):
    """Road-divider nodes projected with the tables' pose and intrinsics land on yellow paint (≤ 2 px)."""
    nusc = NuScenes(TINY.version, str(tiny_root), verbose=False)
    m = NuScenesMap(str(tiny_root), TINY.location)
    nodes = np.array([[n["x"], n["y"]] for r in m.road_divider for n in
                      (m.get("node", t) for t in m.get("line", r["line_token"])["node_tokens"])])
    checked = hits = 0
    for scene in nusc.scene:
        if _condition(scene["description"]) != "day":
            continue
        sample = nusc.get("sample", scene["first_sample_token"])
        sd = nusc.get("sample_data", sample["data"]["CAM_FRONT"])
        R, t, K = _camera(nusc, sd)
        pc = (np.column_stack([nodes, np.zeros(len(nodes))]) - t) @ R
        keep = (pc[:, 2] > 6.0) & (pc[:, 2] < 25.0)
        uv = (pc[keep] @ K.T)[:, :2] / pc[keep][:, 2:3]
        img = cv2.imread(nusc.get_sample_data_path(sd["token"]))[..., ::-1].astype(int)
        H, W = img.shape[:2]
        yellow = (img[..., 0] - img[..., 2] > 50) & (img[..., 1] - img[..., 2] > 25)
        for u, v in uv:
            ui, vi = int(round(u)), int(round(v))
            if not (2 <= ui < W - 2 and 2 <= vi < H - 2):
                continue
            checked += 1
            hits += bool(yellow[vi - 2:vi + 3, ui - 2:ui + 3].any())
    assert checked >= 20
    assert hits / checked >= 0.95, (hits, checked)


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_deterministic(tiny_root, tmp_path):
    again = generate_world(tmp_path / "again", TINY, progress=False, workers=1)
    assert _digest(again) == _digest(tiny_root)


def test_conditions_present_and_proportions(tiny_root):
    nusc = NuScenes(TINY.version, str(tiny_root), verbose=False)
    conds = [_condition(s["description"]) for s in nusc.scene]
    assert set(conds) == set(CONDITIONS)
    counts = condition_counts(24)
    assert sum(counts.values()) == 24
    # Three of each night condition: one each for train, the validation carve and test.
    assert counts["day"] > counts["day_rain"] > counts["night"] >= counts["night_rain"] >= 3
    big = condition_counts(400)
    assert abs(big["day"] / 400 - 0.742) < 0.02 and big["night_rain"] < big["night"]


@pytest.mark.slow
def test_default_world_revisits(default_poses_root):
    """≥ 60 % of samples have a sample of another scene within 10 m and 30° (image positions 25 m ahead)."""
    nusc = NuScenes(WorldConfig().version, str(default_poses_root), verbose=False)
    assert len(nusc.scene) == WorldConfig().scenes >= 20
    pos, head, scene = [], [], []
    for sample in nusc.sample:
        sd = nusc.get("sample_data", sample["data"]["CAM_FRONT"])
        R, t, _ = _camera(nusc, sd)
        z = R[:, 2]
        psi = np.arctan2(z[1], z[0])  # optical axis on the ground
        pos.append(t[:2] + 25.0 * np.array([np.cos(psi), np.sin(psi)]))
        head.append(psi)
        scene.append(sample["scene_token"])
    pos, head, scene = np.array(pos), np.array(head), np.array(scene)
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    dang = np.abs((head[:, None] - head[None] + np.pi) % (2 * np.pi) - np.pi)
    match = (dist < 10.0) & (dang < np.deg2rad(30.0)) & (scene[:, None] != scene[None])
    frac = match.any(axis=1).mean()
    assert frac >= 0.6, frac
    conds = {_condition(s["description"]) for s in nusc.scene}
    assert conds == set(CONDITIONS)


def test_refuses_non_empty_out(tiny_root, tmp_path):
    out = tmp_path / "taken"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    for overwrite in (False, True):
        with pytest.raises(FileExistsError, match="not an output of `bev2pr synth`"):
            generate_world(out, TINY, progress=False, overwrite=overwrite)
    assert (out / "keep.txt").read_text() == "mine"


def test_overwrite_replaces_own_output(tmp_path):
    cfg = WorldConfig(scenes=1, seed=1, image_size=(96, 54), frames_per_scene=2, grid=(2, 2))
    out = tmp_path / "w"
    generate_world(out, cfg, progress=False, workers=1)
    (out / cfg.version / "scene.json").write_text("[]")  # edited: replaced by the new world
    with pytest.raises(FileExistsError, match="pass --overwrite"):
        generate_world(out, cfg, progress=False, workers=1)
    generate_world(out, cfg, overwrite=True, progress=False, workers=1)
    assert len(json.loads((out / cfg.version / "scene.json").read_text())) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w"]


@pytest.mark.parametrize("layout", ["nuscenes", "kitti"])
def test_interrupted_run_leaves_nothing(tmp_path, monkeypatch, layout):
    import bev2pr.synth.batch as batch
    from bev2pr.synth.kitti_format import KittiLayoutConfig, generate_kitti_layout

    calls = {"n": 0}
    real = batch._render_job

    def flaky(job):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        real(job)

    monkeypatch.setattr(batch, "_render_job", flaky)
    with pytest.raises(KeyboardInterrupt):
        if layout == "nuscenes":
            cfg = WorldConfig(scenes=1, seed=1, image_size=(96, 54), frames_per_scene=4, grid=(2, 2))
            generate_world(tmp_path / "w", cfg, progress=False, workers=1)
        else:
            cfg = KittiLayoutConfig(image_size=(64, 20), sequences=("00",), frames={"00": 6}, split_points={"00": 3},
                                    grid=(2, 2))
            generate_kitti_layout(tmp_path / "w", cfg, progress=False, workers=1)
    assert list(tmp_path.iterdir()) == []


def test_unknown_location_lists_valid():
    with pytest.raises(ValueError) as err:
        WorldConfig(location="paris").validate()
    for loc in LOCATIONS:
        assert loc in str(err.value)


def test_cli_synth_and_preview(tmp_path, capsys):
    out = tmp_path / "cli"
    png = tmp_path / "preview.png"
    rc = cli_main(["synth", "--out", str(out), "--scenes", "1", "--frames", "2", "--image-size", "96x54",
                   "--seed", "2", "--no-progress", "--workers", "1", "--preview", str(png)])
    assert rc == 0
    assert (out / "v1.0-trainval" / "sample_data.json").is_file()
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 200 and img.shape[1] > 2 * img.shape[0]
    with pytest.raises(SystemExit, match="pass --overwrite"):
        cli_main(["synth", "--out", str(out), "--scenes", "1", "--no-progress"])
    with pytest.raises(SystemExit, match="boston-seaport"):
        cli_main(["synth", "--out", str(tmp_path / "x"), "--location", "paris"])
    with pytest.raises(SystemExit):
        cli_main(["synth", "--out", str(tmp_path / "y"), "--image-size", "big"])


#: The default town's condition counts before --conditions existed (main at 6eda706), by number of scenes.
TABLE2_COUNTS_BEFORE = {
    1: (1, 0, 0, 0), 2: (2, 0, 0, 0), 3: (2, 1, 0, 0), 4: (1, 1, 1, 1), 7: (4, 1, 1, 1), 8: (2, 2, 2, 2),
    11: (5, 2, 2, 2), 12: (3, 3, 3, 3), 24: (14, 4, 3, 3), 48: (33, 9, 3, 3), 100: (73, 18, 6, 3),
    400: (295, 74, 26, 5),
}  # (day, day_rain, night, night_rain)
#: sha256 of the tables that carry the conditions (scene names, descriptions, logs, samples: no floats) of
#: `bev2pr synth --scenes N --frames 2 --image-size 64x36`, written by main at 6eda706.
DEFAULT_TABLES_BEFORE = {
    24: {"scene.json": "5a954ffa0d3d07f26c924671a912ce10b3fa2afc9a253ca1da07b785b7851882",
         "log.json": "885fcf58753712d10b94620c07f1ff9dbdc59578b6d635e4ce9f306c65cf8cc3",
         "sample.json": "f06a0863a65d31c3c31ea589640ca01371925568fbdf0ba86ad639020120f293"},
    10: {"scene.json": "d1c79111edbe6bbfd144d1550e78ff3bff3f0a42ed920a2f8de0d34c4c54bb00"},
}
TINY_CLI = ["--frames", "2", "--image-size", "64x36", "--workers", "1", "--no-progress"]


def _written_conditions(root: Path) -> dict[str, int]:
    """Scenes per condition as the devkit reads the descriptions."""
    nusc = NuScenes("v1.0-trainval", str(root), verbose=False)
    conds = [_condition(s["description"]) for s in nusc.scene]
    return {c: conds.count(c) for c in CONDITIONS}


@pytest.mark.slow
def test_default_conditions_unchanged_by_the_option(tmp_path, capsys):
    """Without --conditions the town is the one main wrote before the option: the same counts for every size, the
    same tables; and Table 2's own shares, asked for, write that town byte for byte."""
    for n, (day, day_rain, night, night_rain) in TABLE2_COUNTS_BEFORE.items():
        assert condition_counts(n) == {"day": day, "day_rain": day_rain, "night": night, "night_rain": night_rain}
    for n, tables in DEFAULT_TABLES_BEFORE.items():
        assert cli_main(["synth", "--out", str(tmp_path / f"w{n}"), "--scenes", str(n), *TINY_CLI]) == 0
        for name, digest in tables.items():
            assert hashlib.sha256((tmp_path / f"w{n}" / "v1.0-trainval" / name).read_bytes()).hexdigest() == digest
    assert cli_main(["synth", "--out", str(tmp_path / "asked"), "--scenes", "24", "--conditions",
                     "day=0.737,day_rain=0.184,night=0.065,night_rain=0.014", *TINY_CLI]) == 0
    assert _digest(tmp_path / "asked") == _digest(tmp_path / "w24")
    assert "24 scenes: day 14, night 3, day_rain 4, night_rain 3" in capsys.readouterr().out


def test_conditions_counts_and_shares_are_written(tmp_path, capsys):
    """Counts are written as given (their sum is the town's size); shares give every asked condition three scenes
    and the rest by largest remainder: 12 scenes at 0.5 / 0.25 / 0.25 are 3 each plus 3 for day (quotas 6, 3, 3).
    `bev2pr index` then prints that town's Table 2."""
    assert cli_main(["synth", "--out", str(tmp_path / "counts"), "--conditions", "day=3,night=3,night_rain=4",
                     *TINY_CLI]) == 0
    assert _written_conditions(tmp_path / "counts") == {"day": 3, "night": 3, "day_rain": 0, "night_rain": 4}
    assert cli_main(["synth", "--out", str(tmp_path / "shares"), "--scenes", "12", "--conditions",
                     "night_rain=0.25,day=0.5,night=0.25", *TINY_CLI]) == 0
    assert _written_conditions(tmp_path / "shares") == {"day": 6, "night": 3, "day_rain": 0, "night_rain": 3}
    capsys.readouterr()
    assert cli_main(["index", "--dataroot", str(tmp_path / "counts"), "--out", str(tmp_path / "idx")]) == 0
    lines = capsys.readouterr().out.splitlines()
    head = lines[0].split()
    samples = np.zeros(4, int)  # D, N, D&R, N&R over the splits' rows
    for line in lines[2:]:
        cells = line.split()
        if cells and cells[0] in ("train", "test", "bev_only"):
            samples += [int(v) for v in cells[1:5]]
    assert head[1:5] == ["D", "N", "D&R", "N&R"] and samples.tolist() == [3 * 2, 3 * 2, 0, 4 * 2], lines


def test_night_is_dark_and_rain_is_soft(tiny_root):
    """Coarse sanity of the conditions on real frames: night frames are darker, rain has less contrast."""
    nusc = NuScenes(TINY.version, str(tiny_root), verbose=False)
    stats: dict[str, list[tuple[float, float]]] = {c: [] for c in CONDITIONS}
    for scene in nusc.scene:
        sd = nusc.get("sample_data", nusc.get("sample", scene["first_sample_token"])["data"]["CAM_FRONT"])
        g = cv2.imread(nusc.get_sample_data_path(sd["token"]), cv2.IMREAD_GRAYSCALE).astype(float)
        lap = cv2.Laplacian(g, cv2.CV_64F).var()
        stats[_condition(scene["description"])].append((g.mean(), lap))
    mean = {c: np.mean([s[0] for s in v]) for c, v in stats.items()}
    assert mean["night"] < 0.65 * mean["day"] and mean["night_rain"] < 0.65 * mean["day_rain"]
    assert np.mean([s[1] for s in stats["day_rain"]]) < np.mean([s[1] for s in stats["day"]])


def test_preview_function(tmp_path):
    out = render_preview(tmp_path / "p.png", WorldConfig(scenes=4, seed=5), width=160)
    img = cv2.imread(str(out))
    assert img.shape[0] == 2 * 90


def test_zbuffer_occlusion():
    """A pole hidden behind a wall changes no pixel; the same pole in front of it does (draw order is
    faces first, poles last, so only a depth test can get the first case right)."""
    from bev2pr.synth import Camera, Renderer
    from bev2pr.synth.world import Pole

    town = build_town(3)
    renderer = Renderer(town)
    face = max(renderer.geometry.faces, key=lambda f: np.ptp(f.pts[:, :2], axis=0).max() * f.pts[:, 2].max())
    c = face.pts.mean(axis=0)
    n = face.normal
    eye = np.array([c[0], c[1], 0.0]) + 14.0 * n + [0, 0, 1.5]
    z = -n
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    K = np.array([[200.0, 0, 160], [0, 200.0, 90], [0, 0, 1]])
    cam = Camera(K=K, R=np.column_stack([x, y, z]), t=eye, width=320, height=180)

    def render_with(pole_xy):
        geo = renderer.geometry
        saved = (geo.poles, geo.pole_xy)
        geo.poles = [Pole(np.asarray(pole_xy), 3.0, 0.4, (0.9, 0.1, 0.1), "pole")]
        geo.pole_xy = np.array([pole_xy])
        try:
            return renderer.render(cam, "day", clean=True).astype(int)
        finally:
            geo.poles, geo.pole_xy = saved

    geo = renderer.geometry
    saved = (geo.poles, geo.pole_xy)
    geo.poles, geo.pole_xy = [], np.zeros((0, 2))
    try:
        empty = renderer.render(cam, "day", clean=True).astype(int)
    finally:
        geo.poles, geo.pole_xy = saved
    behind = render_with(c[:2] - 3.0 * n[:2])
    front = render_with(c[:2] + 4.0 * n[:2])
    assert np.array_equal(behind, empty)
    changed = np.abs(front - empty).sum(axis=-1) > 30
    assert changed[:, 150:170].mean() > 0.05 and changed[:, :100].sum() == 0


def test_every_scene_names_its_condition(tiny_root):
    """The town's own descriptions say day too, so reading it raises no ConditionWarning (a warning every user
    saw on the project's own data would teach them to ignore warnings)."""
    import warnings

    from bev2pr.data import read_front_camera
    from bev2pr.data.reading import ConditionWarning

    with warnings.catch_warnings():
        warnings.simplefilter("error", ConditionWarning)
        samples = read_front_camera(str(tiny_root), "v1.0-trainval", strict_conditions=True)
    assert len(samples)

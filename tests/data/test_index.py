"""The VPR-NuScenes rules on hand-made poses, the index files, and bad input."""
import json
import shutil

import numpy as np
import pytest

from bev2pr.app.cli import main as cli_main
from bev2pr.data import (
    DatasetError,
    IndexConfig,
    VPRIndex,
    build_index,
    build_index_arrays,
    positive_pairs,
    read_front_camera,
)
from bev2pr.geometry import image_position
from bev2pr.protocol import CONDITIONS, condition_from_description, pair_difficulty, query_difficulty
from bev2pr.synth import WorldConfig, generate_world
from bev2pr.utils.io import OutputExistsError


def cam_for_image_position(p_img, heading_deg, ahead=25.0):
    """Camera ground position whose image position (25 m ahead along the heading) is ``p_img``."""
    h = np.deg2rad(heading_deg)
    return np.asarray(p_img, float) - ahead * np.array([np.cos(h), np.sin(h)])


HALF = IndexConfig(test_fraction=0.5)


def arrays(entries, config=HALF):
    """entries: (scene, condition, p_img, heading_deg[, location])."""
    scene = [e[0] for e in entries]
    cond = [e[1] for e in entries]
    loc = [e[4] if len(e) > 4 else "boston-seaport" for e in entries]
    cam = np.array([cam_for_image_position(e[2], e[3]) for e in entries])
    heading = np.deg2rad([e[3] for e in entries])
    return build_index_arrays(scene, loc, cond, cam, heading, config)


def pairs_of(res):
    return {tuple(p) for p in res["positives"].tolist()}


def raw_pairs(entries):
    """Positive pairs before any split, from cameras placed to see ``p_img``."""
    cam = np.array([cam_for_image_position(e[2], e[3]) for e in entries])
    heading = np.deg2rad([e[3] for e in entries])
    xy = image_position(cam, heading)
    assert np.allclose(xy, [e[2] for e in entries])
    return {tuple(p) for p in positive_pairs(xy, heading, np.array([e[0] for e in entries]),
                                             np.array(["x"] * len(entries))).tolist()}


def test_distance_threshold_strict():
    xy = np.array([[0.0, 0.0], [9.9, 0.0], [0.0, 100.0], [10.1, 100.0]])
    heading = np.zeros(4)
    pairs = positive_pairs(xy, heading, np.array(["a", "b", "c", "d"]), np.array(["x"] * 4))
    assert pairs.tolist() == [[0, 1]]
    exact = positive_pairs(np.array([[0.0, 0.0], [10.0, 0.0]]), np.zeros(2), np.array(["a", "b"]),
                           np.array(["x", "x"]))
    assert len(exact) == 0  # "< 10 m"


def test_angle_threshold_strict():
    xy = np.zeros((2, 2))
    for deg, expected in [(29.0, 1), (31.0, 0), (-29.0, 1), (359.0 - 30.5, 0)]:
        pairs = positive_pairs(xy, np.deg2rad([0.0, deg]), np.array(["a", "b"]), np.array(["x", "x"]))
        assert len(pairs) == expected, deg
    # Across ±180°: 175° and -175° are 10° apart.
    pairs = positive_pairs(xy, np.deg2rad([175.0, -175.0]), np.array(["a", "b"]), np.array(["x", "x"]))
    assert len(pairs) == 1


def test_same_place_is_the_pair_rule_one_pair_at_a_time():
    from bev2pr.protocol import same_place

    rng = np.random.default_rng(3)
    xy, heading = rng.uniform(0, 25, (40, 2)), rng.uniform(-np.pi, np.pi, 40)
    pairs = {tuple(p) for p in positive_pairs(xy, heading, np.arange(40).astype(str), np.array(["x"] * 40))}
    for i in range(40):
        for j in range(i + 1, 40):
            same = same_place(xy[i], xy[j], heading[i], heading[j])
            assert type(same) is bool  # JSON-writable (bev2pr query --json)
            assert same == ((i, j) in pairs), (i, j)


def test_rules_use_image_positions():
    # Cameras 50 m apart facing each other see the same place 25 m ahead, but views differ by 180°.
    assert raw_pairs([("a", "day", (0, 0), 0.0), ("b", "day", (0, 0), 180.0)]) == set()
    # 9.9 m vs 10.1 m between image positions, same heading, other scenes.
    assert raw_pairs([("a", "day", (0, 0), 90.0), ("b", "day", (9.9, 0), 90.0), ("c", "day", (0, 10.1), 90.0)]) == {
        (0, 1)}
    # Cameras 30 m apart on one road see image positions 30 m apart: no positive even though the
    # cameras' views overlap; cameras side by side at 9 m do.
    assert raw_pairs([("a", "day", (0, 0), 0.0), ("b", "day", (30, 0), 0.0)]) == set()
    assert raw_pairs([("a", "day", (0, 0), 0.0), ("b", "day", (0, 9), 0.0)]) == {(0, 1)}


def test_same_scene_and_other_location_never_positive():
    res = arrays([("a", "day", (0, 0), 0.0), ("a", "day", (1, 0), 0.0),
                  ("b", "day", (2, 0), 0.0, "singapore-onenorth")])
    assert len(res["positives"]) == 0
    assert set(res["split"]) == {"bev_only"}


TABLE1 = {
    "day": ["easy", "hard", "semi_hard", "hard"],
    "night": ["hard", "easy", "hard", "semi_hard"],
    "day_rain": ["semi_hard", "hard", "easy", "hard"],
    "night_rain": ["hard", "semi_hard", "hard", "easy"],
}


@pytest.mark.parametrize("query", CONDITIONS)
def test_table1_all_pairs(query):
    for positive, expected in zip(["day", "night", "day_rain", "night_rain"], TABLE1[query]):
        assert pair_difficulty(query, positive) == expected, (query, positive)


def test_difficulty_precedence():
    assert query_difficulty("day", ["night", "day_rain", "day"]) == "easy"
    assert query_difficulty("day", ["night", "day_rain"]) == "semi_hard"
    assert query_difficulty("day", ["night", "night_rain"]) == "hard"
    assert query_difficulty("night", []) == "none"
    # Through the index: a day query with a night and a rain positive is semi-hard.
    res = arrays([("q", "day", (0, 0), 0.0), ("n", "night", (1, 0), 0.0), ("r", "day_rain", (2, 0), 0.0)],
                 IndexConfig(test_fraction=0.5))
    assert set(res["split"]) == {"train"}  # one scene per condition: nothing to split
    assert res["difficulty"].tolist() == ["semi_hard", "hard", "semi_hard"]  # night: only day-lit positives


def test_isolated_scenes_are_bev_only():
    res = arrays([("a", "day", (0, 0), 0.0), ("b", "day", (1, 0), 0.0), ("lonely", "night", (500, 500), 0.0)])
    assert res["split"].tolist()[2] == "bev_only"
    assert res["difficulty"][2] == "none"
    sim = res["scene_similarity"]  # order: a, b, lonely
    assert sim[0, 1] == 1.0 and sim[2].sum() == 0 and sim[:, 2].sum() == 0


def random_world(rng, n_scenes=24, frames=10):
    """Scenes driving along a few shared lines; conditions in all four kinds."""
    entries = []
    for s in range(n_scenes):
        cond = CONDITIONS[s % 4]
        y = 20.0 * (s % 3)
        x0 = rng.uniform(0, 30)
        for f in range(frames):
            entries.append((f"s{s:02d}", cond, (x0 + 4 * f, y + rng.normal(0, 1)), rng.normal(0, 5)))
    return entries


def test_split_deterministic_disjoint_balanced():
    entries = random_world(np.random.default_rng(0))
    a = arrays(entries, IndexConfig(seed=1, test_fraction=0.3))
    b = arrays(entries, IndexConfig(seed=1, test_fraction=0.3))
    assert a["split"].tolist() == b["split"].tolist()
    scene = np.array([e[0] for e in entries])
    cond = np.array([e[1] for e in entries])
    for s in set(scene):
        assert len(set(a["split"][scene == s])) == 1  # a scene lies in one split
    for c in CONDITIONS:  # every condition in both splits
        assert {"train", "test"} <= set(a["split"][cond == c])
    # Positives never cross the split, and a query has a positive in its own split.
    for q, p in a["positives"]:
        assert a["split"][q] == a["split"][p] and scene[q] != scene[p]
    has = np.zeros(len(entries), bool)
    has[a["positives"][:, 0]] = True
    assert ((a["difficulty"] != "none") == has).all()
    seeds = {tuple(arrays(entries, IndexConfig(seed=s))["split"].tolist()) for s in range(4)}
    assert len(seeds) > 1


def test_kdtree_equals_brute_force():
    rng = np.random.default_rng(5)
    n = 600
    xy = rng.uniform(0, 60, (n, 2))
    heading = rng.uniform(-np.pi, np.pi, n)
    scene = rng.integers(0, 20, n).astype(str)
    loc = np.where(rng.random(n) < 0.8, "a", "b")
    fast = {tuple(p) for p in positive_pairs(xy, heading, scene, loc).tolist()}
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    ang = np.abs((heading[:, None] - heading[None] + np.pi) % (2 * np.pi) - np.pi)
    ok = (d < 10) & (ang < np.deg2rad(30)) & (scene[:, None] != scene[None]) & (loc[:, None] == loc[None])
    i, j = np.nonzero(np.triu(ok, 1))
    assert fast == set(zip(i.tolist(), j.tolist()))


def test_condition_from_description():
    assert condition_from_description("Night, rain, intersection, peds") == "night_rain"
    assert condition_from_description("Rain, parking lot") == "day_rain"
    assert condition_from_description("NIGHT, big street") == "night"
    assert condition_from_description("Drain works, train station, nightclub") == "day"
    assert condition_from_description("Heavy rainfall, night") == "night_rain"


@pytest.fixture(scope="module")
def tiny_index(tiny_root):
    return build_index(read_front_camera(tiny_root, "v1.0-trainval"))


def test_index_files_round_trip(tiny_index, tmp_path):
    out = tiny_index.save(tmp_path / "idx")
    assert sorted(p.name for p in out.iterdir()) == [".bev2pr-output.json", "meta.json", "positives.csv",
                                                     "samples.csv"]
    header = (out / "samples.csv").read_text().splitlines()[0].split(",")
    for col in ["sample_data_token", "scene_name", "location", "timestamp", "condition", "split", "difficulty",
                "x", "y", "heading_deg", "image"]:
        assert col in header
    meta = json.loads((out / "meta.json").read_text())
    assert meta["config"]["dist_m"] == 10.0 and len(meta["tables_sha256"]) == 64 and meta["nuscenes_devkit"]
    back = VPRIndex.load(out, expect=IndexConfig())
    assert back.tokens.tolist() == tiny_index.tokens.tolist()
    assert back["split"].tolist() == tiny_index["split"].tolist()
    assert {tuple(p) for p in back.positives.tolist()} == {tuple(p) for p in tiny_index.positives.tolist()}
    assert np.allclose(back["x"], tiny_index["x"], atol=1e-3)
    assert set(back["condition"]) <= set(CONDITIONS)
    assert set(back["difficulty"]) <= {"easy", "semi_hard", "hard", "none"}
    again = back.save(tmp_path / "again")  # a loaded index saves too, byte for byte the same files
    for name in ("samples.csv", "positives.csv", "meta.json"):
        assert (again / name).read_text() == (out / name).read_text(), name


def test_index_with_other_thresholds_refused(tiny_index, tmp_path):
    out = tiny_index.save(tmp_path / "idx")
    with pytest.raises(DatasetError, match=r"dist_m: index has 10.0, asked 12.0"):
        VPRIndex.load(out, expect=IndexConfig(dist_m=12.0))


def test_image_position_matches_camera_heading(tiny_index, tiny_root):
    """x, y are 25 m ahead of the camera along the optical axis (not the x axis of the quaternion)."""
    from nuscenes.nuscenes import NuScenes
    from pyquaternion import Quaternion

    nusc = NuScenes("v1.0-trainval", str(tiny_root), verbose=False)
    for k in [0, 7, 20]:
        sd = nusc.get("sample_data", tiny_index.tokens[k])
        ep = nusc.get("ego_pose", sd["ego_pose_token"])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        q = Quaternion(ep["rotation"]) * Quaternion(cs["rotation"])
        axis = np.asarray(q.rotate([0.0, 0.0, 1.0]))
        t = np.array(ep["translation"]) + Quaternion(ep["rotation"]).rotate(cs["translation"])
        expect = t[:2] + 25.0 * axis[:2] / np.linalg.norm(axis[:2])
        assert np.allclose([tiny_index["x"][k], tiny_index["y"][k]], expect, atol=1e-6)
        assert abs(np.arctan2(axis[1], axis[0]) - np.deg2rad(tiny_index["heading_deg"][k])) < 1e-6


def test_bad_dataroots(tiny_root, tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        read_front_camera(tmp_path / "nothing", "v1.0-trainval")
    with pytest.raises(DatasetError, match=r"v1.0-mini does not exist.*found versions: v1.0-trainval"):
        read_front_camera(tiny_root, "v1.0-mini")
    broken = tmp_path / "broken"
    shutil.copytree(tiny_root / "v1.0-trainval", broken / "v1.0-trainval")
    (broken / "v1.0-trainval" / "ego_pose.json").unlink()
    with pytest.raises(DatasetError, match=r"lacks the table\(s\) ego_pose.json"):
        read_front_camera(broken, "v1.0-trainval")
    no_images = tmp_path / "no_images"
    shutil.copytree(tiny_root / "v1.0-trainval", no_images / "v1.0-trainval")
    with pytest.raises(DatasetError, match=r"map raster .*maps/[0-9a-f]+\.png .* is missing"):
        read_front_camera(no_images, "v1.0-trainval")
    shutil.copytree(tiny_root / "maps", no_images / "maps")
    samples = read_front_camera(no_images, "v1.0-trainval")
    with pytest.raises(DatasetError, match=rf"{len(samples)} of {len(samples)} CAM_FRONT images are missing.*"
                                           r"the first is samples/CAM_FRONT/"):
        samples.check_images()


def test_no_positives_is_an_error(tmp_path):
    root = generate_world(tmp_path / "one", WorldConfig(scenes=1, seed=1, image_size=(96, 54), frames_per_scene=3,
                                                        grid=(2, 2)), progress=False, workers=1)
    with pytest.raises(DatasetError, match="no sample .* has a positive"):
        build_index(read_front_camera(root, "v1.0-trainval"))


@pytest.mark.slow
def test_default_town_index(default_poses_root, tmp_path, capsys):
    rc = cli_main(["index", "--dataroot", str(default_poses_root), "--out", str(tmp_path / "idx")])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "D&R" in printed and "train" in printed and "test" in printed
    idx = VPRIndex.load(tmp_path / "idx")
    for split in ("train", "test"):
        rows = idx.rows(split)
        assert set(idx["condition"][rows]) == set(CONDITIONS), split
    test_rows = idx.rows("test")
    assert {"easy", "semi_hard", "hard"} <= set(idx["difficulty"][test_rows])
    assert not set(idx["scene_name"][idx.rows("train")]) & set(idx["scene_name"][test_rows])


def test_index_folder_is_checked(tiny_index, tiny_root, tmp_path):
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    with pytest.raises(OutputExistsError, match="not an output of `bev2pr index`"):
        tiny_index.save(busy)
    out = tiny_index.save(tmp_path / "idx")
    with pytest.raises(OutputExistsError, match="pass --overwrite"):
        tiny_index.save(out)
    tiny_index.save(out, overwrite=True)  # rebuilding an index folder is fine
    assert sorted(p.name for p in tmp_path.iterdir()) == ["busy", "idx"]  # no temporary folders left
    samples = read_front_camera(tiny_root, "v1.0-trainval")
    VPRIndex.load(out, tables_sha256=samples.tables_sha256)
    with pytest.raises(DatasetError, match=r"was built from the tables of .* not from those of the tables given"):
        VPRIndex.load(out, tables_sha256="0" * 64)
    # positives.csv of another build: a clear error, not a KeyError.
    (out / "positives.csv").write_text("query_token,positive_token\nabc,def\n")
    with pytest.raises(DatasetError, match="positives.csv: line 2 names sample abc .* different builds"):
        VPRIndex.load(out)


def test_arrays_accept_lists():
    res = build_index_arrays(["a", "b"], ["l", "l"], ["day", "day"], [[0, 0], [1, 0]], [0.0, 0.1])
    assert sorted(res["split"].tolist()) == ["test", "train"]  # two connected day scenes: one each
    assert len(res["positives"]) == 0 and res["difficulty"].tolist() == ["none", "none"]

"""nuscenes-devkit's map API on the synthetic town: BitMap's two layers, lane records with their edge lines and
arcline paths, and the ego driving along its lanes, in Boston (right-hand traffic) and Singapore (left-hand).

Every check goes through the devkit's own calls and geometry, not through the generator's internals.
"""
import json
import math

import numpy as np
import pytest
from nuscenes.map_expansion import arcline_path_utils as arcline
from nuscenes.map_expansion.bitmap import BitMap
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.nuscenes import NuScenes
from pyquaternion import Quaternion
from shapely.geometry import Point

from bev2pr.data import read_front_camera
from bev2pr.data.errors import DatasetError
from bev2pr.protocol import SYNTH_FORMAT
from bev2pr.synth import WorldConfig, generate_world
from bev2pr.utils.io import OUTPUT_MARKER
from helpers import TINY

# Left-hand traffic, a few longer drives: enough ego poses on lanes, away from their ends.
SINGAPORE = WorldConfig(scenes=4, seed=5, image_size=(96, 54), frames_per_scene=20, grid=(3, 3),
                        location="singapore-onenorth")
RESOLUTION = 0.5  # m, the devkit's own default for lanes


@pytest.fixture(scope="module", params=["boston", "singapore"])
def town(request, tmp_path_factory):
    """``(dataroot, config, NuScenes, NuScenesMap)`` of the tiny Boston town and of a small Singapore one."""
    if request.param == "boston":
        root, cfg = request.getfixturevalue("tiny_root"), TINY
    else:
        cfg = SINGAPORE
        root = generate_world(tmp_path_factory.mktemp("singapore") / "root", cfg, progress=False)
    nusc = NuScenes(cfg.version, str(root), verbose=False)
    return root, cfg, nusc, NuScenesMap(str(root), cfg.location)


def _heading(v: np.ndarray) -> float:
    return math.atan2(v[1], v[0])


def _angle(a: float, b: float) -> float:
    """|a − b| in degrees, in [0, 180]."""
    return abs(math.degrees(arcline.principal_value(a - b)))


def test_bitmap_opens_both_layers(town):
    root, cfg, nusc, m = town
    prior = BitMap(str(root), cfg.location, "semantic_prior").image
    base = BitMap(str(root), cfg.location, "basemap").image
    # 10 px/m over the map's canvas, like nuScenes' rasters (canvas_edge is their size / 10).
    expected = (math.ceil(m.canvas_edge[1] * 10 - 1e-6), math.ceil(m.canvas_edge[0] * 10 - 1e-6))
    assert prior.shape == base.shape == expected
    # The map record names the file BitMap opened: nuScenes' own token and file name of the location.
    (record,) = nusc.map
    assert record["category"] == "semantic_prior" and record["filename"] == f"maps/{record['token']}.png"
    assert nusc.get("map", nusc.log[0]["map_token"]) is record
    assert (root / record["filename"]).is_file()
    # The semantic prior marks the drivable area (row 0 = north): every ego position lies on one value of it,
    # which most of the map (blocks, sidewalks) does not have.
    xy = np.array([p["translation"][:2] for p in nusc.ego_pose])
    rows = prior.shape[0] - 1 - np.floor(xy[:, 1] * 10).astype(int)
    cols = np.floor(xy[:, 0] * 10).astype(int)
    on = np.unique(prior[rows, cols])
    assert len(on) == 1 and (prior == on[0]).mean() < 0.5
    assert base.std() > 5  # a picture of the ground, not a blank


def test_lane_records_edge_lines_and_arcline_paths(town):
    root, cfg, nusc, m = town
    assert len(m.lane) >= 8
    for lane in m.lane:
        token = lane["token"]
        polygon = m.extract_polygon(lane["polygon_token"])
        assert polygon.is_valid
        path = m.get_arcline_path(token)
        assert path and m.discretize_lanes([token], RESOLUTION)[token]
        poses = np.array(arcline.discretize_lane(path, RESOLUTION))
        length = arcline.length_of_lane(path)
        assert length > 10.0 and np.all(np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1) <= RESOLUTION + 1e-6)
        # The arcline path runs inside the lane, its yaws along its own positions, and its pieces join.
        assert all(polygon.buffer(0.01).contains(Point(p)) for p in poses[:, :2]), token
        step = np.diff(poses[:, :2], axis=0)
        moving = np.linalg.norm(step, axis=1) > 1e-3
        assert max(_angle(_heading(d), y) for d, y in zip(step[moving], poses[:-1][moving, 2])) < 1.0
        for a, b in zip(path[:-1], path[1:]):
            end = arcline.pose_at_length(a, sum(a["segment_length"]))
            assert math.dist(end[:2], b["start_pose"][:2]) < 0.01 and _angle(end[2], b["start_pose"][2]) < 1.0
        # Edge lines: nodes of the lane's polygon, straight across the lane at the first and the last pose.
        exterior = set(lane["exterior_node_tokens"])
        for key, pose in (("from_edge_line_token", poses[0]), ("to_edge_line_token", poses[-1])):
            assert set(m.get("line", lane[key])["node_tokens"]) <= exterior
            line = m.extract_line(lane[key])
            ends = np.asarray(line.coords)[[0, -1]]
            across = ends[1] - ends[0]
            tangent = np.array([math.cos(pose[2]), math.sin(pose[2])])
            # Across, not along: within 30° of the normal (the town's warp shears its intersections a little).
            assert abs(across @ tangent) / np.linalg.norm(across) < math.sin(math.radians(30)), (token, key)
            assert line.distance(Point(pose[:2])) < 0.05, (token, key)
            sides = [tangent[0] * (e - pose[:2])[1] - tangent[1] * (e - pose[:2])[0] for e in ends]
            assert sides[0] * sides[1] < 0 and 3.0 < line.length < 5.0, (token, key)  # spans the lane (3.5 m)
        # From its from-edge to its to-edge: the arcline's start and end are the two ends of the lane.
        assert math.dist(poses[0, :2], poses[-1, :2]) > 0.9 * length


def test_ego_drives_along_its_lanes(town):
    """The lane under each ego pose (get_closest_lane) points the ego's way: along its arcline at least 6 m from
    the lane's ends, and never against it (the drives round their corners from a few metres before a lane ends)."""
    root, cfg, nusc, m = town
    checked = far = 0
    for ego in nusc.ego_pose:
        x, y = ego["translation"][:2]
        yaw = Quaternion(ego["rotation"]).yaw_pitch_roll[0]
        if not m.layers_on_point(x, y, ["lane"])["lane"]:
            continue  # in an intersection: the town has no lane connectors
        token = m.get_closest_lane(x, y)
        assert token, (x, y)
        closest, _ = arcline.project_pose_to_lane((x, y, yaw), m.get_arcline_path(token), RESOLUTION)
        err = _angle(closest[2], yaw)
        lane = m.get("lane", token)
        to_ends = min(m.extract_line(lane[k]).distance(Point(x, y)) for k in ("from_edge_line_token",
                                                                              "to_edge_line_token"))
        assert err < 75.0, (token, x, y, err)
        if to_ends >= 6.0:
            assert err < 5.0, (token, x, y, err)
            far += 1
        checked += 1
    assert checked >= 0.6 * len(nusc.ego_pose) and far >= 0.3 * len(nusc.ego_pose), (checked, far)


def test_town_records_its_format_and_an_old_one_is_refused(town, tmp_path):
    root, cfg, nusc, m = town
    assert json.loads((root / OUTPUT_MARKER).read_text())["format"] == SYNTH_FORMAT
    if cfg is not SINGAPORE:
        return
    # A town of the format before (no "format" in its marker) is refused by the readers, saying what to do.
    marker = json.loads((root / OUTPUT_MARKER).read_text())
    del marker["format"]
    (root / OUTPUT_MARKER).write_text(json.dumps(marker))
    try:
        with pytest.raises(DatasetError, match=rf"town of format 1 .*reads town format {SYNTH_FORMAT}.*"
                                               rf"bev2pr synth --out {root} --overwrite"):
            read_front_camera(str(root), cfg.version)
    finally:
        marker["format"] = SYNTH_FORMAT
        (root / OUTPUT_MARKER).write_text(json.dumps(marker))
    assert len(read_front_camera(str(root), cfg.version)) == len(nusc.sample)

"""`bev2pr synth --format kitti`: the KITTI Odometry layout of the synthetic world, read back by bev2pr's KITTI reader
and checked against the drives it was written from (brute-force positives, KITTI 00's calibration, the level
camera); and the town seen through KITTI's camera (`--camera kitti`), read by nuscenes-devkit."""
from pathlib import Path

import numpy as np
import pytest

from bev2pr.app.cli import main as cli_main
from bev2pr.data.kitti import KITTIOdometryDataModule, read_calib, read_sequence
from bev2pr.data.transforms import ResizeCrop
from bev2pr.protocol import KITTI_CAMERA_HEIGHT_M
from bev2pr.synth import KittiLayoutConfig, WorldConfig, generate_kitti_layout, generate_world
from bev2pr.synth.kitti_format import KITTI00_CALIB, plan_kitti_drives
from bev2pr.synth.world import build_town

# Two sequences in a 2×2 town (one loop round its four streets): 06 long enough to come back over its start after
# its split point, 02 too short to.
CONFIG = KittiLayoutConfig(seed=2, image_size=(64, 20), sequences=("06", "02"), frames={"06": 500, "02": 40},
                           split_points={"06": 250, "02": 20}, grid=(2, 2))


@pytest.fixture(scope="module")
def layout(tmp_path_factory) -> Path:
    return generate_kitti_layout(tmp_path_factory.mktemp("kitti") / "root", CONFIG, workers=2, progress=False)


@pytest.fixture(scope="module")
def drives():
    return {d.name: d for d in plan_kitti_drives(CONFIG, build_town(CONFIG.seed, *CONFIG.grid, drive_left=True))}


def test_the_files_are_kittis(layout):
    for name, n in (("06", 500), ("02", 40)):
        folder = layout / "sequences" / name
        assert sorted(p.name for p in (folder / "image_2").iterdir()) == [f"{i:06d}.png" for i in range(n)]
        times = np.loadtxt(folder / "times.txt")
        np.testing.assert_allclose(times, np.arange(n) * 0.1, atol=1e-9)  # 10 Hz
        calib = read_calib(folder / "calib.txt")
        assert list(calib) == ["P0", "P1", "P2", "P3", "Tr"]
        # KITTI 00's numbers, rows 0 and 1 scaled from 1241×376 to 64×20.
        scale = np.array([64 / 1241, 20 / 376, 1.0])[:, None]
        for key in ("P0", "P1", "P2", "P3"):
            np.testing.assert_allclose(calib[key].reshape(3, 4), np.reshape(KITTI00_CALIB[key], (3, 4)) * scale,
                                       rtol=1e-11)
        np.testing.assert_allclose(calib["Tr"], KITTI00_CALIB["Tr"], rtol=1e-11)
        assert np.loadtxt(layout / "poses" / f"{name}.txt").shape == (n, 12)


def test_the_reader_reads_the_drives_they_were_written_from(layout, drives):
    for name, drive in drives.items():
        seq = read_sequence(layout, name)
        assert seq.image_size == (64, 20) and len(seq) == len(drive.cam0)
        np.testing.assert_allclose(seq.intrinsics, [[718.856 * 64 / 1241, 0, 607.1928 * 64 / 1241],
                                                    [0, 718.856 * 20 / 376, 185.2157 * 20 / 376], [0, 0, 1]])
        # image_2's centre, about 6 cm left of camera 0 (x right, y down, z forward).
        np.testing.assert_allclose(seq.centre, [-0.0599, 0.00113, -0.00378], atol=5e-5)
        # The reader's ground positions are the drive's image_2 positions, up to one rigid motion of the plane:
        # every distance between two frames agrees (poses are written with 7 digits).
        ours = drive.image2[:, :2]
        read = seq.positions
        pick = np.random.default_rng(0).choice(len(ours), size=(300, 2))
        np.testing.assert_allclose(np.linalg.norm(read[pick[:, 0]] - read[pick[:, 1]], axis=1),
                                   np.linalg.norm(ours[pick[:, 0]] - ours[pick[:, 1]], axis=1), atol=2e-3)
        # The level camera: the height (y) never changes, and camera 0 sits 1.65 m above the road.
        np.testing.assert_allclose(seq.poses[:, 1, 3], 0.0, atol=1e-6)
        np.testing.assert_allclose(drive.cam0[:, 2], KITTI_CAMERA_HEIGHT_M)
        np.testing.assert_allclose(np.einsum("nij,nik->njk", seq.poses[:, :, :3], seq.poses[:, :, :3]),
                                   np.broadcast_to(np.eye(3), (len(seq), 3, 3)), atol=1e-5)


def test_positives_are_the_brute_force_ones(layout, drives):
    dm = KITTIOdometryDataModule(str(layout), sequences=["06", "02"], split_points={"06": 250, "02": 20},
                                 transform=ResizeCrop((64, 20)), num_workers=0)
    dm.setup("test")
    expected, offset = [], 0
    for name in ("06", "02"):
        xy, split = drives[name].image2[:, :2], drives[name].split
        for q in range(split, len(xy)):
            for d in range(split):
                if np.hypot(*(xy[q] - xy[d])) < 5.0:
                    expected.append((q + offset, d + offset))
        offset += len(xy)
    got = {tuple(p) for p in dm.positives.tolist()}
    near_border = set(expected) ^ got
    assert len(near_border) <= 2, near_border  # pairs within a millimetre of 5 m may fall either side
    assert dm.counts["06"]["query"] >= 30  # the drive came back over its own path after the split
    # 02 never comes back: only its first queries, a few metres past the split, have a positive (the frames just
    # before it, as in BEVPlace's protocol on KITTI).
    assert 0 < dm.counts["02"]["query"] < 10 and dm.counts["02"]["query"] + dm.counts["02"]["left_out"] == 20


def test_the_drive_comes_back_the_same_way_round(drives):
    d = drives["06"]
    xy, head = d.image2[:, :2], d.heading
    dist = np.linalg.norm(xy[d.split:, None] - xy[None, :d.split], axis=2)
    q = np.nonzero(dist.min(1) < 5.0)[0]
    nearest = dist[q].argmin(1)  # a query's nearest database frame looks the same way (but in corners)
    same_way = np.einsum("ij,ij->i", head[d.split + q], head[nearest]) > np.cos(np.deg2rad(30))
    assert len(q) >= 30 and same_way.mean() > 0.95


def test_pitch_tilts_the_camera_down():
    cfg = KittiLayoutConfig(seed=2, image_size=(64, 20), sequences=("06",), frames={"06": 30},
                            split_points={"06": 10}, grid=(2, 2), pitch_deg=5.0)
    drive = plan_kitti_drives(cfg, build_town(2, 2, 2, drive_left=True))[0]
    axis = drive.rotation[:, :, 2]  # the optical axis, global frame (z up)
    np.testing.assert_allclose(np.degrees(np.arcsin(axis[:, 2])), -5.0, atol=1e-9)
    np.testing.assert_allclose(drive.cam0[:, 2], KITTI_CAMERA_HEIGHT_M)  # the pitch turns, it does not lift


def test_the_town_through_kittis_camera(tmp_path):
    from nuscenes.nuscenes import NuScenes

    cfg = WorldConfig(scenes=1, seed=1, image_size=(124, 38), frames_per_scene=2, grid=(2, 2), camera="kitti")
    root = generate_world(tmp_path / "w", cfg, progress=False, workers=1)
    nusc = NuScenes(cfg.version, str(root), verbose=False)
    cs = nusc.calibrated_sensor[0]
    np.testing.assert_allclose(cs["camera_intrinsic"], [[718.856 * 124 / 1241, 0, 607.1928 * 124 / 1241],
                                                        [0, 718.856 * 38 / 376, 185.2157 * 38 / 376], [0, 0, 1]],
                               rtol=1e-3)
    assert cs["translation"][2] == KITTI_CAMERA_HEIGHT_M
    # Level: the optical axis (camera z) is the ego's x, horizontal.
    from pyquaternion import Quaternion

    np.testing.assert_allclose(Quaternion(cs["rotation"]).rotation_matrix[:, 2], [1, 0, 0], atol=1e-12)
    # The same town and drives as the nuScenes camera's: only the sensor changed.
    other = NuScenes(cfg.version, str(generate_world(tmp_path / "n", WorldConfig(
        scenes=1, seed=1, image_size=(124, 38), frames_per_scene=2, grid=(2, 2)), progress=False, workers=1)),
        verbose=False)
    assert [p["translation"] for p in nusc.ego_pose] == [p["translation"] for p in other.ego_pose]


@pytest.mark.parametrize("args, message", [
    (["--format", "kitti", "--sequences", "02", "--sequence-frames", "02:10", "--split-points", "02:10"],
     "leave no query"),
    (["--format", "kitti", "--sequences", "07"], "sequences outside Table 6 need both"),
    (["--format", "kitti", "--split-points", "00"], "SEQUENCE:N pairs"),
    (["--format", "kitti", "--sequence-frames", "03:100"], "names sequences that are not written"),
    (["--format", "kitti", "--camera", "kitti"], "always has KITTI's camera"),
    (["--format", "kitti", "--scenes", "3"], "belong to the nuScenes town"),
    (["--pitch", "2"], "belong to --format kitti"),
])
def test_bad_kitti_options_are_refused_before_any_work(tmp_path, capsys, args, message):
    out = tmp_path / "k"
    with pytest.raises(SystemExit) as err:
        cli_main(["synth", "--out", str(out), "--no-progress", *args])
    assert message in str(err.value) + capsys.readouterr().err
    assert not out.exists()

"""VPR-datasets-downloader file names (``bev2pr.app.vpr_names``): each field of hand-written names, the compass
heading in poses.csv's convention, a folder read into the PoseTable that poses.csv gives, and the folder errors.
The CLI cases (eval, place build) are in test_eval.py, beside its tiny checkpoints."""
import math
import warnings

import numpy as np
import pytest
from PIL import Image

from bev2pr.app.poses import PosesError, read_poses
from bev2pr.app.vpr_names import (
    PoseSourceWarning,
    compass_to_heading_deg,
    dataset_folders,
    parse_name,
    read_folder,
    to_metres_any,
)


def test_every_field_of_a_full_name():
    n = parse_name("@0584347.71@4477443.34@17@T@040.44453@-079.95474@Hs8Kq_p-1@05@090@003@@@20130801_1230@night@.jpg")
    assert (n.utm_east, n.utm_north, n.zone_number, n.zone_letter) == (584347.71, 4477443.34, 17, "T")
    assert (n.latitude, n.longitude, n.pano_id, n.tile_num) == (40.44453, -79.95474, "Hs8Kq_p-1", "05")
    assert (n.heading, n.pitch, n.roll, n.height, n.timestamp, n.note) == (90.0, 3.0, None, None, "20130801_1230",
                                                                            "night")
    assert n.zone == "17T" and n.hemisphere == "N" and n.heading_deg == 0.0


def test_sparse_names():
    # Nordland: a made-up line, no zone, no lat/lon; the frame number as the pano_id.
    n = parse_name("@0@00012.5@@@@@7@@@@@@@@.jpg")
    assert (n.utm_east, n.utm_north, n.zone_number, n.zone_letter, n.pano_id) == (0.0, 12.5, None, None, "7")
    assert n.zone == "" and n.hemisphere is None and math.isnan(n.heading_deg)
    # A name may stop after any field; the southern hemisphere (Sydney, 56H).
    n = parse_name("@334000.5@6252000.25@56@h@.png")
    assert (n.utm_east, n.utm_north, n.zone, n.hemisphere, n.note) == (334000.5, 6252000.25, "56H", "S", "")


@pytest.mark.parametrize("compass, want", [(0, 90), (90, 0), (180, -90), (270, -180), (359, 91), (45.5, 44.5)])
def test_compass_heading_becomes_counter_clockwise_from_east(compass, want):
    assert compass_to_heading_deg(compass) == pytest.approx(want)
    assert parse_name(f"@1@2@17@T@@@@@{compass}@@@@@@.jpg").heading_deg == pytest.approx(want)


@pytest.mark.parametrize("name, message", [
    ("@@4477443.34@17@T@.jpg", r"UTM_east is empty; a VPR-datasets-downloader name needs UTM_east and UTM_north"),
    ("@584347.71@@17@T@.jpg", r"UTM_north is empty"),
    ("@east@4477443.34@17@T@.jpg", r"UTM_east is 'east', expected a number of metres"),
    ("@nan@4477443.34@17@T@.jpg", r"UTM_east is 'nan', expected a number of metres"),
    ("@1@2@61@T@.jpg", r"UTM_zone_number is '61', expected a UTM zone, 1 to 60"),
    ("@1@2@17@I@.jpg", r"UTM_zone_letter is 'I', expected a latitude band"),
    ("@1@2@17@@.jpg", r"UTM_zone_number is '17' but UTM_zone_letter is empty; give both"),
    ("@1@2@@T@.jpg", r"UTM_zone_letter is 'T' but UTM_zone_number is empty"),
    ("@1@2@17@T@@@@@north@.jpg", r"heading is 'north', expected degrees clockwise from north"),
    ("@1@2@3@4@5@6@7@8@9@10@11@12@13@14@15@.jpg", r"the name has 15 fields between @ signs; the format has 14"),
    ("img_1.jpg", r"the name does not start with @, so it holds no position"),
])
def test_a_bad_name_is_one_error_naming_the_file(name, message):
    with pytest.raises(PosesError, match=message) as err:
        parse_name(name, f"/data/q/{name}")
    assert str(err.value).startswith(f"/data/q/{name}: ") and "\n" not in str(err.value)


def _images(folder, names):
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        Image.new("RGB", (8, 8)).save(folder / name)
    return folder


def test_a_folder_reads_as_the_poses_csv_table_would(tmp_path):
    names = ["@584300.00@4477400.00@17@T@@@a@@000@@@@@x@.jpg", "@584310.00@4477405.00@17@U@@@b@@@@@@@@.jpg"]
    folder = _images(tmp_path / "names", names)
    (folder / "sub").mkdir()
    Image.new("RGB", (8, 8)).save(folder / "sub" / "@584320.00@4477410.00@17@T@@@c@@270@@@@@@.jpg")
    t = read_folder(folder, "--database")
    assert t.format == "vpr-datasets-downloader" and t.units == "metres" and len(t) == 3
    assert t.image == [*names, "sub/@584320.00@4477410.00@17@T@@@c@@270@@@@@@.jpg"]  # subfolders too, sorted
    assert np.array_equal(t.position, [[584300, 4477400], [584310, 4477405], [584320, 4477410]])
    assert t.heading_deg[0] == 90 and np.isnan(t.heading_deg[1]) and t.heading_deg[2] == -180
    assert t.columns["pano_id"] == ["a", "b", "c"] and t.columns["note"] == ["x", "", ""]
    (xy,), frame = to_metres_any([t])
    assert np.array_equal(xy, t.position)
    assert frame["zone"] == 17 and frame["hemisphere"] == "N" and frame["name"] == "UTM zone 17 (17T, 17U)"
    # The same folder with a poses.csv: it wins, and a warning names both.
    (folder / "poses.csv").write_text("image,x,y\n" + "".join(f"{n},{i},0\n" for i, n in enumerate(names)))
    with pytest.warns(PoseSourceWarning, match=r"--database .*names has a poses.csv and 3 image\(s\) named by "
                                               r"VPR-datasets-downloader \(e.g. @584300.00@.*\): reading .*names/"
                                               r"poses.csv, not the names"):
        t = read_folder(folder, "--database")
    assert t.format == "poses.csv" and np.array_equal(t.position, [[0, 0], [1, 0]])
    # A poses.csv folder without such names reads as read_poses does, and without a warning.
    plain = _images(tmp_path / "plain", ["0.png"])
    (plain / "poses.csv").write_text("image,lat,lon\n0.png,47.0,8.5\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        t = read_folder(plain)
    assert t.format == "poses.csv" and np.array_equal(t.position, read_poses(plain).position)


def test_folder_errors(tmp_path):
    with pytest.raises(PosesError, match=r"--queries .*none is not a folder"):
        read_folder(tmp_path / "none", "--queries")
    (tmp_path / "empty").mkdir()
    with pytest.raises(PosesError, match=r"--queries .*empty is empty"):
        read_folder(tmp_path / "empty", "--queries")
    _images(tmp_path / "plain", ["0.jpg"])
    with pytest.raises(PosesError, match=r"--queries .*plain holds no poses.csv and no image named @UTM_east@UTM_north"
                                         r"@.*\(VPR-datasets-downloader\); it needs images and a poses.csv"):
        read_folder(tmp_path / "plain", "--queries")
    _images(tmp_path / "south", ["@1@2@17@T@.jpg", "@1@2@17@M@.jpg"])
    with pytest.raises(PosesError, match=r"mixes UTM zones: .*south/@1@2@17@M@.jpg is in zone 17 \(southern "
                                         r"hemisphere\) but .*south/@1@2@17@T@.jpg in zone 17 \(northern"):
        read_folder(tmp_path / "south")
    _images(tmp_path / "nozone", ["@1@2@@@.jpg", "@3@4@17@T@.jpg"])
    with pytest.raises(PosesError, match=r"nozone/@1@2@@@.jpg is in no zone but .*nozone/@3@4@17@T@.jpg in zone 17"):
        read_folder(tmp_path / "nozone")


def test_dataset_layout(tmp_path):
    for split in ("train", "test"):
        for part in ("database", "queries"):
            (tmp_path / "pitts30k" / "images" / split / part).mkdir(parents=True)
    db, q = dataset_folders(tmp_path / "pitts30k", "train")
    assert (db, q) == (tmp_path / "pitts30k" / "images" / "train" / "database",
                       tmp_path / "pitts30k" / "images" / "train" / "queries")
    with pytest.raises(PosesError, match=r"--dataset .*pitts30k has no .*images/val \(the layout is "
                                         r"ROOT/images/<split>/database and ROOT/images/<split>/queries\); its "
                                         r"splits: test, train"):
        dataset_folders(tmp_path / "pitts30k", "val")
    with pytest.raises(PosesError, match=r"--dataset .*missing is not a folder; a VPR-datasets-downloader dataset "
                                         r"is ROOT/images/<split>/database"):
        dataset_folders(tmp_path / "missing")
    with pytest.raises(PosesError, match=r"images holds no split folder"):
        dataset_folders(tmp_path / "pitts30k" / "images" / "test")

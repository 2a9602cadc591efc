"""Bad input to ``bev2pr eval`` and ``bev2pr.load(...).describe`` (the contract: tests/conftest.py): one line each,
naming what is wrong and what would do, and no results file left behind."""
import re

import numpy as np
import pytest
from PIL import Image

import bev2pr
from bev2pr.app.images import ImageInputError
from helpers import listing, run_cli, write_tiny_stage2


@pytest.fixture(scope="module")
def bev_ckpt(stage1_ckpt, tmp_path_factory):
    path = tmp_path_factory.mktemp("bad_eval") / "bev.ckpt"
    write_tiny_stage2(path, stage1_ckpt, structural=True)
    return path


def _folder(path, header="image,x,y,heading_deg", rows=None, n=3, extra=()):
    path.mkdir(parents=True)
    for i in range(n):
        Image.new("RGB", (96, 54), (10 * i, 20, 30)).save(path / f"{i}.png")
    for name in extra:
        Image.new("RGB", (96, 54)).save(path / name)
    rows = rows if rows is not None else [f"{i}.png,{i * 2.0},0,90" for i in range(n)]
    (path / "poses.csv").write_text("\n".join([header, *rows]) + "\n")
    return path


def _eval(bev_ckpt, tmp_path, capsys, *flags):
    before = listing(tmp_path)
    msg = run_cli(["eval", "--ckpt", str(bev_ckpt), "--database", str(tmp_path / "db"), "--queries",
                   str(tmp_path / "q"), "--out", str(tmp_path / "results.json"), "--no-progress", *flags], capsys)
    assert listing(tmp_path) == before  # nothing written
    return msg


CASES = {
    "a missing column": (dict(header="image,x,heading_deg", rows=["0.png,1,0", "1.png,2,0", "2.png,3,0"]), {}, [],
                         r"q/poses.csv lacks the column\(s\) y; header image,x,y \(metres\) or image,lat,lon"),
    "images without poses": (dict(extra=("stray.jpg",)), {}, [],
                             r"1 image\(s\) of .*q have no line in .*q/poses.csv \(e.g. stray.jpg\): give each its "
                             r"pose, or move it out"),
    "an empty folder": ("empty", {}, [], r"--queries .*q is empty; it needs images and a poses.csv"),
    "latitude out of range": (dict(header="image,lat,lon", rows=["0.png,95.0,8.5", "1.png,47,8.5", "2.png,47,8.5"]),
                              {}, [], r"q/poses.csv: line 2: lat is 95, out of range: a latitude lies in −90…90"),
    "mixed units in one file": (dict(header="image,x,y,lat,lon", rows=["0.png,1,2,47,8", "1.png,1,2,47,8",
                                                                         "2.png,1,2,47,8"]), {}, [],
                                r"q/poses.csv has both x,y \(metres\) and lat,lon \(degrees\) columns: mixed units"),
    "mixed units across folders": (dict(header="image,lat,lon", rows=["0.png,47.0,8.5", "1.png,47,8.5",
                                                                      "2.png,47,8.5"]), {}, [],
                                   r"mixed units: .*db/poses.csv gives x,y in metres but .*q/poses.csv gives lat,lon"),
    "a bad number": (dict(rows=["0.png,1,north,0", "1.png,2,0,0", "2.png,3,0,0"]), {}, [],
                     r"q/poses.csv: line 2: y is 'north', expected a finite number \(metres\)"),
    "a heading limit without headings": (dict(rows=["0.png,0,0,", "1.png,2,0,", "2.png,4,0,"]), {},
                                         ["--max-heading-deg", "30"],
                                         r"--max-heading-deg needs every image's heading_deg, but .*q/poses.csv line 2 "
                                         r"\(0.png\) has none"),
    "an unknown subsets column": ({}, {}, ["--subsets", "condition"],
                                  r"q/poses.csv has no column 'condition' \(--subsets\); its columns: image, x, y"),
    "an unknown sequence column": ({}, {}, ["--exclude-same-sequence", "drive"],
                                   r"db/poses.csv has no column 'drive' \(--exclude-same-sequence of --database\)"),
    "a camera missing for a BEV model": ({}, {}, [], r"bev.ckpt has the structural \(BEV\) stream, which needs each "
                                                     r"image's camera, and --database .*db has none: give --camera "
                                                     r"camera.json"),
    "no query with a positive": (dict(rows=["0.png,500,0,90", "1.png,502,0,90", "2.png,504,0,90"]), {}, [],
                                 r"no query has a database image within 25 m: recall is undefined; check that both "
                                 r"folders' poses are in one frame and units"),
    "a bad radius": ({}, {}, ["--radius", "-5"], r"argument --radius: must be > 0, got -5"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_eval_refuses(case, bev_ckpt, tmp_path, capsys):
    q_kw, db_kw, flags, message = CASES[case]
    _folder(tmp_path / "db", **db_kw)
    if q_kw == "empty":
        (tmp_path / "q").mkdir()
    else:
        _folder(tmp_path / "q", **q_kw)
    msg = _eval(bev_ckpt, tmp_path, capsys, *flags)
    assert msg.startswith("bev2pr eval: ") or "error: argument" in msg, msg
    assert re.search(message, msg), msg


def test_eval_refuses_a_stage1_checkpoint(stage1_ckpt, tmp_path, capsys):
    _folder(tmp_path / "db")
    _folder(tmp_path / "q")
    msg = run_cli(["eval", "--ckpt", str(stage1_ckpt), "--database", str(tmp_path / "db"), "--queries",
                   str(tmp_path / "q"), "--out", str(tmp_path / "r.json")], capsys)
    assert "stage1.ckpt is a Stage I checkpoint (bev2pr bev fit); eval takes a Stage II checkpoint of bev2pr vpr fit" \
        in msg


def test_describe_refuses(bev_ckpt):
    model = bev2pr.load(bev_ckpt, device="cpu")
    image = np.zeros((54, 96, 3), np.uint8)
    with pytest.raises(ImageInputError, match=r"bev.ckpt has the structural \(BEV\) stream, which needs each image's "
                                              r"camera: describe\(images, cameras=...\)"):
        model.describe([image])
    camera = {"width": 96, "height": 54, "camera_intrinsic": [[50, 0, 48], [0, 50, 27], [0, 0, 1]],
              "rotation": [0.5, -0.5, 0.5, -0.5], "translation": [0, 0, 1.5]}
    with pytest.raises(ImageInputError, match=r"image 0 is a float32 array of shape \(54, 96, 3\); give RGB "
                                              r"\(H, W, 3\) uint8 \(multiply floats in \[0, 1\] by 255"):
        model.describe([image.astype(np.float32)], camera)
    with pytest.raises(ImageInputError, match=r"image 0 is 48×27 but its camera is for 96×54 images"):
        model.describe([image[::2, ::2]], camera)
    with pytest.raises(ImageInputError, match=r"camera lacks 'rotation'"):
        model.describe([image], {k: v for k, v in camera.items() if k != "rotation"})
    with pytest.raises(ImageInputError, match=r"image 0 is a uint8 array of shape \(54, 96\); give RGB"):
        model.describe(image[..., 0], camera)  # grey
    with pytest.raises(ImageInputError, match=r"image 0 is a list; give an RGB"):
        model.describe([[1, 2, 3]], camera)
    assert model.describe(image, camera).shape == (1, 48)

"""Bad input to ``bev2pr eval`` and ``bev2pr.load(...).describe`` (the contract: tests/conftest.py): one line each,
naming what is wrong and what would do, and no results file left behind."""
import codecs
import json
import re
import subprocess
import sys
import warnings

import cv2
import numpy as np
import pytest
from PIL import Image

import bev2pr
from bev2pr.app.describe import DeviceError
from bev2pr.app.images import ImageInputError, VehicleCamera
from bev2pr.app.poses import PosesError, read_poses
from bev2pr.errors import Bev2prError
from helpers import listing, run_cli, unprivileged, write_tiny_stage2


@pytest.fixture(scope="module")
def bev_ckpt(stage1_ckpt, tmp_path_factory):
    path = tmp_path_factory.mktemp("bad_eval") / "bev.ckpt"
    write_tiny_stage2(path, stage1_ckpt, structural=True)
    return path


#: A camera of the 96×54 images of :func:`_folder`.
CAMERA = {"width": 96, "height": 54, "camera_intrinsic": [[50, 0, 48], [0, 50, 27], [0, 0, 1]],
          "rotation": [0.5, -0.5, 0.5, -0.5], "translation": [0, 0, 1.5]}


def _camera(path, **changes):
    path.write_text(json.dumps({**CAMERA, **changes}))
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
    "one image listed twice in two spellings": (dict(rows=["0.png,0,0,90", "1.png,2,0,90", "2.png,4,0,90",
                                                           "./0.png,6,0,90"]), {}, [],
                                                r"q/poses.csv: line 5 repeats the image './0.png' of line 2 \(as "
                                                r"'0.png': the same file\); give each image one line"),
    "a poses.csv separated by ;": (dict(header="image;x;y;heading_deg", rows=[f"{i}.png;{i}.0;0;90"
                                                                              for i in range(3)]), {}, [],
                                   r"q/poses.csv lacks the column image \(its header 'image;x;y;heading_deg' is "
                                   r"separated by ';'; poses.csv is comma-separated"),
    "a device torch does not know": ({}, {}, ["--device", "gpu"],
                                     r"^bev2pr eval: --device 'gpu' is not a torch device; give cpu, cuda, cuda:N or "
                                     r"mps$"),
    "a GPU the machine lacks": ({}, {}, ["--device", "cuda:99"],
                                r"^bev2pr eval: --device 'cuda:99': this machine has (no CUDA GPU; give cpu|\d+ CUDA "
                                r"GPU\(s\), cuda:0 … cuda:\d+)"),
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


#: poses.csv files that are the same table in another encoding: read as the UTF-8 one is.
TABLE = "image,x,y,heading_deg\n0.png,0,0,90\nZürich.png,2,0,90\n2.png,4,0,90\n"
SAME_TABLE = {
    "UTF-8 with a BOM (Excel's 'CSV UTF-8')": codecs.BOM_UTF8 + TABLE.encode(),
    "UTF-16 LE with a BOM, comma-separated (Windows PowerShell's >)": codecs.BOM_UTF16_LE + TABLE.encode("utf-16-le"),
    "UTF-16 BE with a BOM": codecs.BOM_UTF16_BE + TABLE.encode("utf-16-be"),
    "CRLF line ends": TABLE.replace("\n", "\r\n").encode(),
}


@pytest.mark.parametrize("case", list(SAME_TABLE))
def test_poses_csv_in_another_unicode_encoding_is_read(case, tmp_path):
    folders = []
    for name, data in (("utf8", TABLE.encode()), ("other", SAME_TABLE[case])):
        folder = _folder(tmp_path / name, n=3)
        (folder / "1.png").rename(folder / "Zürich.png")  # found only when the name is decoded right
        (folder / "poses.csv").write_bytes(data)
        folders.append(read_poses(folder, every_image=True))
    want, got = folders
    assert got.image == want.image == ["0.png", "Zürich.png", "2.png"]
    assert np.array_equal(got.position, want.position) and np.array_equal(got.heading_deg, want.heading_deg)


BAD_ENCODINGS = {  # poses.csv bytes → the message
    "Excel's 'Unicode text' (UTF-16 LE with a BOM, tabs)": (
        TABLE.replace(",", "\t").encode("utf-16"),
        r"q/poses.csv lacks the column image \(its header 'image\\tx\\ty\\theading_deg' is separated by tabs; "
        r"poses.csv is comma-separated: save it as UTF-8 CSV \(Excel: Save As → 'CSV UTF-8 \(Comma delimited\)'\)\)"),
    "UTF-16 LE without a BOM": (TABLE.encode("utf-16-le"),
                                r"q/poses.csv holds NUL bytes \(line 1\), which CSV text never does: UTF-16 without "
                                r"a byte-order mark, or not a text file; save it as UTF-8 CSV"),
    "UTF-16 BE without a BOM": (TABLE.encode("utf-16-be"), r"q/poses.csv holds NUL bytes \(line 1\)"),
    "UTF-16 with a BOM, cut to an odd length": (TABLE.encode("utf-16")[:-1],
                                                r"q/poses.csv starts with a UTF-16 byte-order mark but is not UTF-16 "
                                                r"text \(truncated data at byte \d+\); save it as UTF-8 CSV"),
    "Latin-1": (TABLE.encode("latin-1"), r"q/poses.csv is not UTF-8 text: line 3 holds the byte 0xfc, which UTF-8 "
                                         r"does not allow there \(Latin-1 or Windows-1252, as Excel's plain 'CSV "
                                         r"\(Comma delimited\)' saves accents\?\); save it as UTF-8 CSV"),
    "Windows-1252": ((TABLE.replace("heading_deg", "heading_deg,condition").replace("90\n", "90,night – rain\n")
                      .encode("cp1252")), r"q/poses.csv is not UTF-8 text: line 2 holds the byte 0x96"),
    "binary garbage": (np.random.default_rng(0).integers(0, 256, 512, dtype=np.uint8).tobytes(),
                       r"q/poses.csv holds NUL bytes \(line \d+\), which CSV text never does"),
    "binary garbage without NUL bytes": (bytes(range(128, 256)) * 4,
                                         r"q/poses.csv is not UTF-8 text: line 1 holds the byte 0x80"),
    "an Excel workbook": (b"PK\x03\x04\x14\x00\x06\x00" + bytes(64),
                          r"q/poses.csv is a ZIP archive \(an Excel workbook .xlsx\?\), not CSV text; save it as "
                          r"UTF-8 CSV"),
    "a quote never closed": (('image,x,y\n0.png,0,0\n"1.png,2,0\n' + "2.png,4,0\n" * 20_000).encode(),
                             r"q/poses.csv: line 3: field larger than field limit \(\d+\) \(a '\"' never closed\?\); "
                             r"header image,x,y"),
}


@pytest.mark.parametrize("case", list(BAD_ENCODINGS))
def test_eval_refuses_a_poses_csv_that_is_not_utf8_text(case, bev_ckpt, tmp_path, capsys):
    data, message = BAD_ENCODINGS[case]
    _folder(tmp_path / "db")
    _folder(tmp_path / "q")
    (tmp_path / "q" / "poses.csv").write_bytes(data)
    msg = _eval(bev_ckpt, tmp_path, capsys)
    assert msg.startswith("bev2pr eval: ") and "\n" not in msg, msg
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
    camera = CAMERA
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


def test_eval_refuses_an_empty_poses_csv(bev_ckpt, tmp_path, capsys):
    _folder(tmp_path / "db")
    _folder(tmp_path / "q")
    (tmp_path / "q" / "poses.csv").write_bytes(b"")
    msg = _eval(bev_ckpt, tmp_path, capsys)
    assert re.search(r"q/poses.csv is empty \(0 bytes\); it needs a header image,x,y", msg), msg


def test_image_paths_are_compared_normalised(tmp_path):
    folder = _folder(tmp_path / "f", rows=["0.png,0,0,90", "1.png,2,0,90", "2.png,4,0,90", "sub/../1.png,6,0,90"])
    (folder / "sub").mkdir()
    with pytest.raises(PosesError, match=r"line 5 repeats the image 'sub/../1.png' of line 3 \(as '1.png'"):
        read_poses(folder)
    (folder / "poses.csv").write_text("image,x,y\n./0.png,0,0\n1.png,2,0\nsub/../2.png,4,0\n")
    table = read_poses(folder, every_image=True)  # no image left "unlisted" by its spelling
    assert table.image == ["0.png", "1.png", "2.png"]


BAD_CAMERAS = {  # what --camera (or the folder's camera.json) holds → the message
    "negative focal lengths": (dict(camera_intrinsic=[[-50, 0, 48], [0, -50, 27], [0, 0, 1]]),
                               r"'camera_intrinsic' has focal lengths fx = -50, fy = -50; both must be positive"),
    "zero focal lengths": (dict(camera_intrinsic=[[0, 0, 48], [0, 0, 27], [0, 0, 1]]),
                           r"'camera_intrinsic' has focal lengths fx = 0, fy = 0; both must be positive pixels"),
    "a transposed matrix": (dict(camera_intrinsic=[[50, 0, 0], [0, 50, 0], [48, 27, 1]]),
                            r"'camera_intrinsic' is \[\[50.0, .*\]\], not a pinhole matrix \[\[fx, 0, cx\], "
                            r"\[0, fy, cy\], \[0, 0, 1\]\] .*\(transposed\?"),
}


@pytest.mark.parametrize("where", ["--camera", "the folder's camera.json"])
@pytest.mark.parametrize("case", list(BAD_CAMERAS))
def test_eval_refuses_a_bad_camera(case, where, bev_ckpt, tmp_path, capsys):
    changes, message = BAD_CAMERAS[case]
    _folder(tmp_path / "db")
    _folder(tmp_path / "q")
    cam = _camera(tmp_path / "db" / "camera.json", **changes)
    flags = ["--camera", str(cam)] if where == "--camera" else []
    msg = _eval(bev_ckpt, tmp_path, capsys, *flags)
    assert re.search(rf"camera file .*db/camera.json: {message}", msg), msg
    assert "a camera.json holds {\"width\": W" in msg  # what would be right


def test_eval_refuses_camera_and_a_camera_column(bev_ckpt, tmp_path, capsys):
    """--camera beside a camera column: refused whatever --camera holds (here: a key missing), never ignored."""
    for name in ("db", "q"):
        _folder(tmp_path / name, header="image,x,y,heading_deg,camera",
                rows=[f"{i}.png,{i * 2.0},0,90,rig.json" for i in range(3)])
        _camera(tmp_path / name / "rig.json")
    broken = tmp_path / "db" / "camera.json"
    broken.write_text(json.dumps({k: v for k, v in CAMERA.items() if k != "rotation"}))
    msg = _eval(bev_ckpt, tmp_path, capsys, "--camera", str(broken))
    assert re.search(r"--camera .*db/camera.json was given, and .*db/poses.csv has a camera column too .*give one "
                     r"of the two: drop --camera to use the column, or drop the column", msg), msg


def _cut_jpeg(path):
    rng = np.random.default_rng(0)
    cv2.imwrite(str(path), cv2.resize(rng.integers(0, 256, (9, 16, 3), dtype=np.uint8), (96, 54)))
    whole = path.read_bytes()
    path.write_bytes(whole[:len(whole) // 2])
    return path


def test_a_jpeg_cut_short_is_refused_by_name(bev_ckpt, tmp_path, capfd):
    """capfd: stderr at the file descriptor, where libjpeg writes its own ``Premature end of JPEG file``."""
    _folder(tmp_path / "db")
    _folder(tmp_path / "q", rows=["0.png,0,0,90", "1.png,2,0,90", "2.png,4,0,90", "cut.jpg,6,0,90"])
    cut = _cut_jpeg(tmp_path / "q" / "cut.jpg")
    _camera(tmp_path / "db" / "camera.json")
    capfd.readouterr()
    msg = _eval(bev_ckpt, tmp_path, capfd, "--camera", str(tmp_path / "db" / "camera.json"))
    assert re.search(rf"^bev2pr eval: {re.escape(str(cut))} is a JPEG cut short \(\d+ bytes, no end-of-image "
                     rf"marker: an interrupted copy or download\?\)[^\n]*$", msg), msg
    assert capfd.readouterr().err == ""  # our line (the SystemExit's) is all the command prints
    model = bev2pr.load(bev_ckpt, device="cpu")
    with pytest.raises(ImageInputError, match=rf"image 0 {re.escape(str(cut))} is a JPEG cut short"):
        model.describe(cut, CAMERA)
    with pytest.raises(ImageInputError, match=r"^image 0 is a JPEG cut short \(\d+ bytes"):
        model.describe(cut.read_bytes(), CAMERA)
    assert capfd.readouterr().err == ""
    with pytest.raises(ImageInputError, match=r"image 0: the PIL image \(mode 'RGB'\) cannot be read as RGB \(image "
                                              r"file is truncated"):
        model.describe(Image.open(cut), CAMERA)
    whole = tmp_path / "whole.jpg"
    whole.write_bytes(cut.read_bytes() + b"")  # a whole JPEG with bytes after its end marker is read
    cv2.imwrite(str(whole), np.zeros((54, 96, 3), np.uint8))
    whole.write_bytes(whole.read_bytes() + b"\0" * 64)
    assert model.describe(whole, CAMERA).shape == (1, 48)


def test_describe_decodes_the_bytes_of_an_image_file(bev_ckpt, tmp_path):
    """Bytes (an HTTP response's body, ``open(path, 'rb').read()``) give the descriptor of the file they are."""
    model = bev2pr.load(bev_ckpt, device="cpu")
    rgb = cv2.resize(np.random.default_rng(1).integers(0, 256, (9, 16, 3), dtype=np.uint8), (96, 54))
    for name in ("a.jpg", "a.png"):
        cv2.imwrite(str(tmp_path / name), rgb)
        data = (tmp_path / name).read_bytes()
        want = model.describe(tmp_path / name, CAMERA)
        for form in (data, bytearray(data), memoryview(data)):
            assert np.array_equal(model.describe(form, CAMERA), want), (name, type(form))
        pair = model.describe([tmp_path / name] * 2, CAMERA)  # a batch of two: the same shape, the same sums
        assert np.array_equal(model.describe([data, tmp_path / name], CAMERA), pair)


def test_describe_refuses_what_is_no_image_by_what_it_is(bev_ckpt, tmp_path):
    model = bev2pr.load(bev_ckpt, device="cpu")
    fix = r"; give the bytes of an image file \(open\(path, 'rb'\).read\(\)\), its path, an RGB \(H, W, 3\) uint8"
    with pytest.raises(ImageInputError, match=rf"^image 0 is 12 bytes that cv2 cannot decode as an image \(not an "
                                              rf"image file's content, or cut short\){fix}"):
        model.describe(b"not an image", CAMERA)
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((54, 96, 3), np.uint8))
    with pytest.raises(ImageInputError, match=r"^image 0 is \d+ bytes that cv2 cannot decode as an image \(they "
                                              r"spell a file's path: give it as a str\)"):
        model.describe(str(tmp_path / "a.png").encode(), CAMERA)
    with pytest.raises(ImageInputError, match=r"^image 0 is 0 bytes that cv2 cannot decode"):
        model.describe(bytearray(), CAMERA)
    with pytest.raises(ImageInputError, match=r"^images is an int; give one image \(an RGB \(H, W, 3\) uint8 "
                                              r"numpy array, a PIL image, an image file or its bytes\) or a sequence "
                                              r"of them$"):
        model.describe(42, CAMERA)
    with pytest.raises(ImageInputError, match=r"^image 1 is an int; give an RGB"):
        model.describe([np.zeros((54, 96, 3), np.uint8), 7], CAMERA)
    with pytest.raises(ImageInputError, match=r"^camera is a bytes; give a camera.json file"):
        model.describe(np.zeros((54, 96, 3), np.uint8), json.dumps(CAMERA).encode())
    with pytest.raises(ImageInputError, match=r"^camera is an int; give a camera.json file"):
        model.describe(np.zeros((54, 96, 3), np.uint8), 5)
    with pytest.raises(Bev2prError, match=r"^checkpoint is a bytes; give the path of a Stage II checkpoint file"):
        bev2pr.load(bev_ckpt.read_bytes()[:64])


def _corrupt_jpeg(path):
    """A JPEG whose entropy-coded data is hit by restart markers mid-scan: cv2 decodes it, libjpeg complains."""
    cv2.imwrite(str(path), cv2.resize(np.random.default_rng(0).integers(0, 256, (9, 16, 3), dtype=np.uint8), (96, 54)))
    data = bytearray(path.read_bytes())
    data[len(data) // 2:len(data) // 2 + 40] = b"\xff\xd0" * 20
    path.write_bytes(bytes(data))
    return path


def test_decoder_messages_become_our_one_line(bev_ckpt, tmp_path, capfd):
    """What libjpeg and libpng print to stderr is named by file: an error's reason, or a warning of its own."""
    model = bev2pr.load(bev_ckpt, device="cpu")
    corrupt = _corrupt_jpeg(tmp_path / "corrupt.jpg")
    assert cv2.imread(str(corrupt)) is not None and "Corrupt JPEG data" in capfd.readouterr().err  # the premise
    for image in (corrupt, corrupt.read_bytes()):
        with pytest.warns(UserWarning, match=r"^image 0.*: the decoder says 'Corrupt JPEG data: [^']*'; cv2 read it "
                                             r"anyway: check that the picture is whole$"):
            assert model.describe(image, CAMERA).shape == (1, 48)
    png = tmp_path / "crc.png"
    cv2.imwrite(str(png), np.zeros((54, 96, 3), np.uint8))
    data = bytearray(png.read_bytes())
    data[29] ^= 0xFF  # the IHDR chunk's CRC (8 bytes of signature, 4 of length, 4 of type, 13 of data)
    png.write_bytes(bytes(data))
    with pytest.raises(ImageInputError, match=rf"^image 0 {re.escape(str(png))} is not an image file cv2 can read "
                                              rf"\(libpng error: IHDR: CRC error\)$"):
        model.describe(png, CAMERA)
    assert capfd.readouterr().err == ""


@pytest.mark.parametrize("encoding", ["utf-8-sig", "utf-16"])
def test_a_camera_json_with_a_bom_is_read(encoding, tmp_path):
    path = tmp_path / "camera.json"
    path.write_bytes(json.dumps(CAMERA).encode(encoding))
    assert VehicleCamera.from_json(path).to_json() == VehicleCamera.from_dict(CAMERA).to_json()


def test_describe_refuses_a_bad_camera(bev_ckpt):
    model = bev2pr.load(bev_ckpt, device="cpu")
    image = np.zeros((54, 96, 3), np.uint8)
    for changes, message in BAD_CAMERAS.values():
        with pytest.raises(ImageInputError, match=rf"^camera: {message}"):
            model.describe(image, {**CAMERA, **changes})
    with pytest.raises(ImageInputError, match=r"^camera 1: 'camera_intrinsic' has focal lengths fx = -50"):
        model.describe([image, image], [CAMERA, {**CAMERA, **BAD_CAMERAS["negative focal lengths"][0]}])
    with pytest.raises(ImageInputError, match=r"^VehicleCamera: 'camera_intrinsic' has focal lengths fx = 0"):
        VehicleCamera(96, 54, np.array([[0, 0, 48], [0, 0, 27], [0, 0, 1.0]]), np.eye(3), np.zeros(3))


def test_describe_reads_16_bit_pil_images_as_cv2_reads_the_file(bev_ckpt, tmp_path):
    model = bev2pr.load(bev_ckpt, device="cpu")
    grey = (np.linspace(0, 65535, 96)[None, :] * np.linspace(0.2, 1, 54)[:, None]).astype(np.uint16)
    png = tmp_path / "g16.png"
    cv2.imwrite(str(png), grey)
    pil = Image.open(png)
    assert pil.mode == "I;16"
    from_file = model.describe(png, CAMERA)
    assert np.array_equal(model.describe(pil, CAMERA), from_file)
    assert not np.allclose(model.describe(pil.convert("RGB"), CAMERA), from_file, atol=1e-3)  # PIL clips to white
    for mode in ("I", "F"):
        with pytest.raises(ImageInputError, match=rf"image 0 is a PIL image of mode '{mode}' .*no one range to scale "
                                                  rf"to 8 bits; give mode RGB or L \(8 bits\) or I;16"):
            model.describe(pil.convert(mode), CAMERA)
    with pytest.raises(ImageInputError, match=r"image 0 is a uint16 array of shape \(54, 96, 3\); give RGB .*divide "
                                              r"by 256"):
        model.describe(np.repeat(grey[..., None], 3, axis=2), CAMERA)


def test_describe_warns_of_tiny_images_and_refuses_slivers(bev_ckpt):
    model = bev2pr.load(bev_ckpt, device="cpu")  # its input: 176×64
    one = {**CAMERA, "width": 1, "height": 1, "camera_intrinsic": [[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]]}
    with pytest.warns(UserWarning, match=r"image 0 is 1×1 pixels: a side under 32 px holds too little of a place \("
                                         r"it is resized to the checkpoint's 176×64 input\)"):
        assert model.describe(np.zeros((1, 1, 3), np.uint8), one).shape == (1, 48)
    tall = {**CAMERA, "height": 2000, "camera_intrinsic": [[50, 0, 48], [0, 50, 1000], [0, 0, 1]]}
    with pytest.warns(UserWarning, match=r"image 0 is 96×2000 pixels: the checkpoint's 176×64 input keeps 1/57 of "
                                         r"its height"):
        model.describe(np.zeros((2000, 96, 3), np.uint8), tall)
    strip = {**CAMERA, "width": 1, "height": 5000, "camera_intrinsic": [[1, 0, 0.5], [0, 1, 2500], [0, 0, 1]]}
    with pytest.raises(ImageInputError, match=r"image 0 is 1×5000 pixels: the checkpoint's 176×64 input would keep "
                                              r"1/13750 of its height .*crop it to an aspect ratio nearer 176:64"):
        model.describe(np.zeros((5000, 1, 3), np.uint8), strip)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.describe([np.zeros((1, 1, 3), np.uint8)] * 5, one)
    lines = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
    assert len(lines) == 4 and lines[-1].startswith("5 images in all are too small or too narrow"), lines
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model.describe(np.zeros((54, 96, 3), np.uint8), CAMERA)  # an ordinary image: no warning


def test_load_refuses_a_device_the_machine_lacks(bev_ckpt):
    with pytest.raises(DeviceError, match=r"^device 'gpu' is not a torch device; give cpu, cuda, cuda:N or mps$"):
        bev2pr.load(bev_ckpt, device="gpu")
    with pytest.raises(Bev2prError, match=r"^device 'cuda:99': this machine has"):
        bev2pr.load(bev_ckpt, device="cuda:99")


@pytest.mark.parametrize("kind", ["text", "truncated"])
def test_eval_refuses_a_checkpoint_torch_cannot_read(kind, bev_ckpt, tmp_path, capsys):
    _folder(tmp_path / "db")
    _folder(tmp_path / "q")
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint\n" if kind == "text" else bev_ckpt.read_bytes()[:4096])
    msg = _eval(bad, tmp_path, capsys)
    reason = "Unsupported operand" if kind == "text" else "PytorchStreamReader failed reading zip archive"
    assert re.search(rf"^bev2pr eval: .*bad.ckpt is not a readable torch checkpoint \(truncated, or not a \.ckpt: "
                     rf"{reason}[^()]*\); give a Stage II checkpoint", msg), msg
    assert "weights_only" not in msg and "arbitrary code" not in msg and "\n" not in msg.strip()
    with pytest.raises(Bev2prError, match=r"bad.ckpt is not a readable torch checkpoint \(truncated") as err:
        bev2pr.load(bad)
    assert "weights_only" not in str(err.value)


OUTPUTS = {  # the flags → the message; each refused before the checkpoint is read (it does not exist here)
    "--out and --picture one file": (["--out", "{tmp}/x.png", "--picture", "{tmp}/x.png"],
                                     r"--out .*x.png and --picture .*x.png are the same file: the picture would "
                                     r"replace the results; give two names"),
    "--picture of a suffix cv2 does not write": (["--picture", "{tmp}/pic.txt"],
                                                 r"--picture .*pic.txt: cv2 writes no image as .txt; give a .png"),
    "--picture without a suffix": (["--picture", "{tmp}/pic"], r"--picture .*pic: cv2 writes no image without a "
                                                                 r"suffix"),
    "--out a folder": (["--out", "{tmp}/afolder"], r"--out .*afolder is a folder; give a file name \(e.g. --out "
                                                   r".*afolder/results.json\)"),
    "--out a folder, --overwrite": (["--out", "{tmp}/afolder", "--overwrite"], r"--out .*afolder is a folder"),
    "--picture a folder": (["--picture", "{tmp}/afolder"], r"--picture .*afolder is a folder; give a file name"),
}


@pytest.mark.parametrize("case", list(OUTPUTS))
def test_eval_checks_its_outputs_before_any_work(case, tmp_path, capsys):
    flags, message = OUTPUTS[case]
    _folder(tmp_path / "db")
    _folder(tmp_path / "q")
    (tmp_path / "afolder").mkdir()
    msg = _eval(tmp_path / "no.ckpt", tmp_path, capsys, *[f.format(tmp=tmp_path) for f in flags])
    assert re.search(message, msg), msg
    assert listing(tmp_path / "afolder") == []


@pytest.mark.parametrize("flag", ["--out", "--picture"])
def test_eval_checks_its_outputs_are_writable_first(flag, tmp_path):
    """Run as an ordinary user would (:func:`helpers.unprivileged`)."""
    prefix = unprivileged([])
    _folder(tmp_path / "db")
    _folder(tmp_path / "q")
    ro = tmp_path / "ro"
    ro.mkdir()
    target = ro / ("results.json" if flag == "--out" else "pic.png")
    others = ["--out", str(tmp_path / "results.json")] if flag == "--picture" else []
    ro.chmod(0o555)
    try:  # no.ckpt does not exist: the output is checked before the checkpoint is read
        out = subprocess.run([*prefix, sys.executable, "-m", "bev2pr", "eval", "--ckpt", str(tmp_path / "no.ckpt"),
                              "--database", str(tmp_path / "db"), "--queries", str(tmp_path / "q"), *others, flag,
                              str(target), "--no-progress"], capture_output=True, text=True, timeout=120)
    finally:
        ro.chmod(0o755)
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr
    assert f"cannot write {flag} {target}: its folder {ro} does not let bev2pr create entries (Permission " \
           f"denied)" in out.stderr, out.stderr
    assert listing(ro) == [] and not (tmp_path / "results.json").exists()


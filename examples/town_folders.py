"""Make a database folder and a query folder, as `bev2pr eval` reads them, from a split of an indexed dataroot.

    python examples/town_folders.py --dataroot data/synth --index-dir data/synth-index --out data/town-folders
    bev2pr eval --ckpt <Stage II checkpoint> --database data/town-folders/database \
        --queries data/town-folders/queries --exclude-same-sequence scene --subsets condition

By default the database is the split's day images and the queries its night images (``--database-conditions``,
``--query-conditions``; ``all`` takes every condition). Each folder gets the images (hard links where the disk
allows, else copies), a ``poses.csv`` with ``image,x,y,heading_deg,token,scene,condition,camera`` (the index's image
positions and view directions, in metres of the map frame) and one ``camera.json`` per camera under ``cameras/``:
the structural stream needs only the camera's height above the ground and its tilt, so the camera's pose in the
map frame (ground at z = 0) serves as its pose on the vehicle.

``--layout vpr-datasets-downloader`` writes the same images as VPR-datasets-downloader formats public test sets
instead: ``OUT/images/<split>/database`` and ``…/queries``, each image named
``@x@y@@@@@token@@heading@@@@@scene@.jpg`` (the map frame's x, y as UTM east, north with no zone, as the
downloader's Nordland; heading as a compass heading, clockwise from north, in whole degrees; the scene as the
note), with no poses.csv and no camera::

    python examples/town_folders.py --dataroot data/synth --index-dir data/synth-index \
        --layout vpr-datasets-downloader --out data/town-vpr
    bev2pr eval --ckpt <visual-only Stage II checkpoint> --dataset data/town-vpr -k 1 5 10 20
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np

from bev2pr.data import VPRIndex
from bev2pr.geometry import quaternions
from bev2pr.protocol import CONDITIONS, SPLITS


def _camera(samples, row: int) -> dict:
    return {"width": int(samples.width[row]), "height": int(samples.height[row]),
            "camera_intrinsic": np.asarray(samples.intrinsics[row]).tolist(),
            "rotation": quaternions(samples.rotation[row][None])[0].tolist(),
            "translation": np.asarray(samples.translation[row]).tolist()}


def write_folder(out: Path, index: VPRIndex, samples, rows: np.ndarray) -> int:
    """Write the images of index ``rows`` with their ``poses.csv`` and cameras to ``out``; returns the count."""
    (out / "cameras").mkdir(parents=True, exist_ok=True)
    lines = []
    for r in rows:
        r = int(r)
        token = str(index.tokens[r])
        src = samples.image_path(r)
        image = f"{token}{src.suffix}"
        try:
            os.link(src, out / image)
        except OSError:
            shutil.copyfile(src, out / image)
        cam = json.dumps(_camera(samples, r), sort_keys=True)
        cam_file = f"cameras/{hashlib.sha256(cam.encode()).hexdigest()[:12]}.json"
        if not (out / cam_file).exists():
            (out / cam_file).write_text(cam + "\n")
        lines.append({"image": image, "x": repr(float(index["x"][r])), "y": repr(float(index["y"][r])),
                      "heading_deg": repr(float(index["heading_deg"][r])), "token": token,
                      "scene": str(index["scene_name"][r]), "condition": str(index["condition"][r]),
                      "camera": cam_file})
    with open(out / "poses.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(lines[0]))
        w.writeheader()
        w.writerows(lines)
    return len(lines)


def write_named_folder(out: Path, index: VPRIndex, samples, rows: np.ndarray) -> int:
    """Write the images of index ``rows`` to ``out`` under VPR-datasets-downloader names (module doc); returns the
    count."""
    out.mkdir(parents=True, exist_ok=True)
    for r in rows:
        r = int(r)
        src = samples.image_path(r)
        compass = (90.0 - float(index["heading_deg"][r])) % 360.0
        name = (f"@{float(index['x'][r]):.2f}@{float(index['y'][r]):.2f}@@@@@{index.tokens[r]}@@"
                f"{int(round(compass)) % 360:03d}@@@@@{index['scene_name'][r]}@{src.suffix}")
        try:
            os.link(src, out / name)
        except OSError:
            shutil.copyfile(src, out / name)
    return len(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataroot", required=True, help="nuScenes dataroot (real or `bev2pr synth` output)")
    p.add_argument("--index-dir", required=True, help="its index folder (`bev2pr index --out`)")
    p.add_argument("--split", default="test", choices=SPLITS, help="the index split to take (default test)")
    p.add_argument("--database-conditions", nargs="+", default=["day"], choices=[*CONDITIONS, "all"])
    p.add_argument("--query-conditions", nargs="+", default=["night"], choices=[*CONDITIONS, "all"])
    p.add_argument("--layout", choices=["poses.csv", "vpr-datasets-downloader"], default="poses.csv",
                   help="poses.csv (default): OUT/database and OUT/queries with a poses.csv each; "
                        "vpr-datasets-downloader: OUT/images/<split>/database and …/queries, positions in the names")
    p.add_argument("--out", required=True, help="a new folder: OUT/database and OUT/queries are written")
    args = p.parse_args(argv)
    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        p.error(f"--out {out} exists and is not empty; give a new folder")
    index = VPRIndex.load(args.index_dir)
    samples = index.samples(args.dataroot)
    rows = index.rows(args.split)
    cond = np.asarray(index["condition"]).astype(str)[rows]
    for name, wanted in (("database", args.database_conditions), ("queries", args.query_conditions)):
        pick = rows if "all" in wanted else rows[np.isin(cond, wanted)]
        if not len(pick):
            p.error(f"split {args.split} has no image under {', '.join(wanted)}")
        if args.layout == "poses.csv":
            print(f"wrote {write_folder(out / name, index, samples, pick)} images to {out / name}")
        else:
            folder = out / "images" / args.split / name
            print(f"wrote {write_named_folder(folder, index, samples, pick)} images to {folder}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

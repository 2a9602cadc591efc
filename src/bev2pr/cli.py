"""The ``bev2pr`` command: ``bev2pr synth …``, ``bev2pr index …``, ``bev2pr bev …`` (LightningCLI)."""
from __future__ import annotations

import argparse
import contextlib
import math
import sys
import warnings
from collections.abc import Sequence

from bev2pr import __version__


def _image_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be WIDTHxHEIGHT in pixels, e.g. 800x450; got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"must be WIDTHxHEIGHT with positive sides, e.g. 800x450; got {text!r}")
    return w, h


def _int(low: int, high: int | None = None):
    """argparse type: an integer in ``[low, high]`` (argparse prefixes the flag's name to the message)."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if v < low or (high is not None and v > high):
            raise argparse.ArgumentTypeError(f"must be ≥ {low}, got {v}" if high is None
                                             else f"must lie in [{low}, {high}], got {v}")
        return v

    return parse


def _float(low: float, high: float | None = None, low_open: bool = False, high_open: bool = False):
    """argparse type: a finite number in the interval ``low … high`` (open or closed ends)."""
    if high is None:
        want = f"be {'>' if low_open else '≥'} {low:g}"
    else:
        want = f"lie in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        bad_low = v <= low if low_open else v < low
        bad_high = high is not None and (v >= high if high_open else v > high)
        if bad_low or bad_high:
            raise argparse.ArgumentTypeError(f"must {want}, got {text}")
        return v

    return parse


def _add_synth(sub) -> None:
    from bev2pr.synth.config import LOCATIONS, WorldConfig

    d = WorldConfig()
    p = sub.add_parser(
        "synth",
        help="generate the synthetic town as a nuScenes dataroot",
        description="Generate a procedural town in genuine nuScenes format (tables, map expansion, CAM_FRONT "
                    "JPEGs) under Day, Night, Day&Rain and Night&Rain. A test and demo world, not real roads.",
    )
    p.add_argument("--out", help="dataroot to write: a new or empty folder, or an earlier `bev2pr synth` output "
                                 "with --overwrite")
    p.add_argument("--scenes", type=_int(1, 10_000), default=d.scenes,
                   help=f"number of ~20 s scenes, 1 to 10000 (default {d.scenes})")
    p.add_argument("--seed", type=_int(0), default=d.seed, help=f"world seed, ≥ 0 (default {d.seed})")
    p.add_argument("--image-size", type=_image_size, default=d.image_size, metavar="WxH",
                   help="CAM_FRONT image size (default 800x450)")
    p.add_argument("--location", default=d.location,
                   help=f"nuScenes map name, one of: {', '.join(LOCATIONS)} (default {d.location})")
    p.add_argument("--version", default=d.version, help=f"table folder name (default {d.version})")
    p.add_argument("--frames", type=_int(2, 2_000), default=d.frames_per_scene,
                   help="keyframes per scene, 2 to 2000 (default 40 = 20 s)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out that an earlier `bev2pr synth` wrote (and an existing --preview)")
    p.add_argument("--workers", type=_int(1, 256), default=None, help="render processes, 1 to 256 (default: the "
                                                                      "cores, at most 8)")
    p.add_argument("--preview", metavar="PNG", help="also write a preview: one place in the four conditions "
                                                   "beside the top-down map")
    p.add_argument("--preview-width", type=_int(64, 2048), default=480, help="width of each preview tile (default 480)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_synth)


def _run_synth(args: argparse.Namespace) -> int:
    from bev2pr.synth.config import WorldConfig
    from bev2pr.synth.generate import check_preview_path, generate_world, render_preview

    if not args.out and not args.preview:
        raise SystemExit("bev2pr synth: give --out DIR (the dataroot to write), --preview PNG, or both")
    cfg = WorldConfig(scenes=args.scenes, seed=args.seed, image_size=args.image_size, location=args.location,
                      version=args.version, frames_per_scene=args.frames)
    with _one_line_errors("synth"):
        cfg.validate()
        if args.preview:
            check_preview_path(args.preview, args.overwrite)  # before minutes of rendering, not after
        if args.out:
            root = generate_world(args.out, cfg, overwrite=args.overwrite, workers=args.workers,
                                  progress=not args.no_progress)
            print(f"wrote {root} (version {cfg.version}, location {cfg.location}, {cfg.scenes} scenes)")
        if args.preview:
            print(f"wrote {render_preview(args.preview, cfg, width=args.preview_width, overwrite=args.overwrite)}")
    return 0


@contextlib.contextmanager
def _one_line_errors(command: str):
    """Turn a ``ValueError`` or ``OSError`` inside into one line, ``bev2pr COMMAND: what is wrong`` (exit status 1)."""
    try:
        yield
    except (ValueError, OSError) as err:
        raise SystemExit(f"bev2pr {command}: {_oserror(err)}") from None


def _oserror(err: Exception) -> str:
    """One line for an error; OS errors say which path and why (``Permission denied: 'data/x'``)."""
    if isinstance(err, OSError) and not isinstance(err, FileExistsError) and err.strerror:
        return f"{err.strerror}: {err.filename}" if err.filename is not None else err.strerror
    return str(err)


def _add_index(sub) -> None:
    from bev2pr.data.index import IndexConfig

    d = IndexConfig()
    p = sub.add_parser(
        "index",
        help="build the VPR-NuScenes index of a dataroot",
        description="Build the VPR-NuScenes index (paper §IV-A): image positions, positives, Table 1 difficulty, "
                    "scene graph and train/test/bev_only split. Writes samples.csv, positives.csv, meta.json "
                    "and prints the paper's Table 2.",
    )
    p.add_argument("--dataroot", required=True, help="nuScenes dataroot (real or `bev2pr synth` output)")
    p.add_argument("--version", default="v1.0-trainval", help="table folder (default v1.0-trainval)")
    p.add_argument("--out", required=True, help="folder for the index files")
    p.add_argument("--dist", type=_float(0, low_open=True), default=d.dist_m,
                   help=f"positive distance threshold, m, > 0 (default {d.dist_m})")
    p.add_argument("--angle", type=_float(0, 180, low_open=True), default=d.angle_deg,
                   help=f"positive view-angle threshold, degrees in (0, 180] (default {d.angle_deg})")
    p.add_argument("--ahead", type=_float(0), default=d.ahead_m,
                   help=f"image position ahead of the camera, m (default {d.ahead_m})")
    p.add_argument("--seed", type=_int(0), default=d.seed, help=f"split seed, ≥ 0 (default {d.seed})")
    p.add_argument("--test-fraction", type=_float(0, 1, low_open=True, high_open=True), default=d.test_fraction,
                   help=f"fraction of each condition's scenes in test, in (0, 1) (default {d.test_fraction})")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out that `bev2pr index` wrote")
    p.add_argument("--strict-conditions", action="store_true",
                   help="fail when a scene description names no condition (instead of reading it as Day and "
                        "warning)")
    p.add_argument("--skip-image-check", action="store_true", help="do not check that every image file exists")
    p.set_defaults(func=_run_index)


def _run_index(args: argparse.Namespace) -> int:
    from bev2pr.data.index import IndexConfig, build_index
    from bev2pr.data.reading import read_front_camera
    from bev2pr.utils.io import check_output_dir

    cfg = IndexConfig(dist_m=args.dist, angle_deg=args.angle, ahead_m=args.ahead, seed=args.seed,
                      test_fraction=args.test_fraction)
    with _one_line_errors("index"):
        cfg.validate()
        check_output_dir(args.out, "index", args.overwrite)  # before reading the whole dataroot
        samples = read_front_camera(args.dataroot, args.version, strict_conditions=args.strict_conditions)
        if not args.skip_image_check:
            samples.check_images()
        index = build_index(samples, cfg)
        out = index.save(args.out, overwrite=args.overwrite)
    print(index.table2())
    print(f"wrote {out}/samples.csv, positives.csv, meta.json ({len(index)} samples, "
          f"{index.meta['positive_pairs']} positive pairs)")
    return 0


def _add_configs(sub) -> None:
    p = sub.add_parser(
        "configs",
        help="list or copy the YAML configs that ship with bev2pr",
        description="The configs of every experiment ship inside the package. `bev2pr configs list` names them "
                    "(Stage I, Table 3, 4, 5 rows on nuScenes, CPU-sized ones for the synthetic town); `bev2pr "
                    "configs copy NAME... DIR` writes them, with the shared files they compose, into DIR for "
                    "`bev2pr bev|vpr fit --config DIR/NAME.yaml`.",
    )
    cmds = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    ls = cmds.add_parser("list", help="name and describe every packaged config")
    ls.add_argument("--paths", action="store_true", help="print each installed file's path instead")
    cp = cmds.add_parser("copy", help="copy configs (or whole folders: bev, vpr, synthetic) into a folder")
    cp.add_argument("names", nargs="+", metavar="NAME", help="config names as `bev2pr configs list` shows them "
                                                             "(e.g. synthetic/vpr_convap_bev), or a folder")
    cp.add_argument("out", metavar="DIR", help="folder to copy into (created if needed)")
    cp.add_argument("--overwrite", action="store_true", help="replace files of the same name in DIR")
    p.set_defaults(func=_run_configs)


def _run_configs(args: argparse.Namespace) -> int:
    from bev2pr.config_files import copy_configs, list_configs

    with _one_line_errors("configs"):
        if args.action == "list":
            configs = list_configs()
            width = max(len(c.name) for c in configs)
            for c in configs:
                print(str(c.path) if args.paths else f"{c.name:<{width}}  {c.summary}")
            return 0
        for path in copy_configs(args.names, args.out, overwrite=args.overwrite):
            print(f"wrote {path}")
    return 0


def _add_report(sub) -> None:
    p = sub.add_parser(
        "report",
        help="results table (paper Table 3), recall@N curves and retrieval examples of Stage II runs",
        description="Read Stage II run folders and their test-split descriptors (`bev2pr vpr predict "
                    "--data.predict_split test`), compute recall@1..25 as `bev2pr vpr test` does, and write "
                    "results.md / results.csv (Table 3 layout, with a Δ row per aggregator run with and without "
                    "BEV), recall_at_n.png and retrieval_examples.png; with --stage1, bev_examples.png.",
    )
    p.add_argument("runs", nargs="+", metavar="RUN",
                   help="Stage II run folder runs/<name>/version_<n>/, or runs/<name>/ for its newest version")
    p.add_argument("--out", help="folder to write (default: report/ beside the first run's <name>/ folder, "
                                 "e.g. runs/report)")
    p.add_argument("--names", nargs="+", metavar="NAME",
                   help="row names, one per RUN in order (default: aggregator and w/o BEV or w/ BEV)")
    p.add_argument("--stage1", metavar="RUN_OR_CKPT",
                   help="a Stage I run folder (or a checkpoint in its checkpoints/) with predictions/ of "
                        "`bev2pr bev predict`: draws its BEV predictions beside the ground truth")
    p.add_argument("--queries", type=_int(1, 32), default=4,
                   help="queries in retrieval_examples.png, hard ones first, 1 to 32 (default 4)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out that `bev2pr report` wrote")
    p.set_defaults(func=_run_report)


def _run_report(args: argparse.Namespace) -> int:
    from bev2pr.report import default_out, find_run, load_runs, results_table, write_report
    from bev2pr.utils.io import check_output_dir

    with _one_line_errors("report"):
        first = find_run(args.runs[0])
        out = args.out or str(default_out(first))
        check_output_dir(out, "report", args.overwrite)  # before reading every run
        runs = load_runs(args.runs, args.names)
        write_report(runs, out, stage1=args.stage1, overwrite=args.overwrite, n_queries=args.queries)
    print(results_table(runs))
    if args.stage1 is None:
        print("BEV predictions: skipped (no --stage1 run given)")
    print(f"wrote {out}/results.md, results.csv, recall_at_n.png, retrieval_examples.png"
          + (", bev_examples.png" if args.stage1 is not None else ""))
    return 0


EXPORT_FORMATS = ("torchscript", "onnx", "both")  # = bev2pr.export.EXPORT_FORMATS (importing it costs torch)


def _add_export(sub) -> None:
    p = sub.add_parser(
        "export",
        help="export a Stage II descriptor network as TorchScript and/or ONNX, checked against the eager model",
        description="Export the descriptor network of a Stage II checkpoint (`bev2pr vpr fit`): uint8 image (and, "
                    "with the structural stream, its camera: intrinsics, post_rot, post_tran, bev_from_camera) → "
                    "the fused descriptor, batch dynamic. Writes model.pt (TorchScript) and/or model.onnx with "
                    "export.json (inputs, frames, input size, normalisation, checksum, versions), after checking "
                    "each against the eager network on one batch (max |difference| ≤ 1e-4 on the L2-normalised "
                    "descriptors); a failed check writes nothing and exits 1.",
    )
    p.add_argument("checkpoint", metavar="CKPT", help="Stage II checkpoint of `bev2pr vpr fit` "
                                                     "(runs/<name>/version_<n>/checkpoints/*.ckpt)")
    p.add_argument("--out", required=True, help="folder to write: new or empty, or an earlier `bev2pr export` "
                                                "output with --overwrite")
    p.add_argument("--format", default="both", choices=EXPORT_FORMATS, dest="fmt",
                   help="torchscript (model.pt), onnx (model.onnx; needs pip install 'bev2pr[export]') or both "
                        "(default both)")
    p.add_argument("--input-size", type=_image_size, default=None, metavar="WxH",
                   help="network input size (default: the training size recorded in the checkpoint, else 704x256)")
    p.add_argument("--batch", type=_int(1, 256), default=3,
                   help="images in the check batch, 1 to 256 (default 3; the export is traced at 2)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out that `bev2pr export` wrote")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_export)


def _run_export(args: argparse.Namespace) -> int:
    from bev2pr.export import ExportCheckError, export_descriptor_model

    with _one_line_errors("export"):
        try:
            result = export_descriptor_model(args.checkpoint, args.out, args.fmt, input_size=args.input_size,
                                             batch=args.batch, overwrite=args.overwrite,
                                             progress=not args.no_progress)
        except ExportCheckError as err:
            for check in err.checks:
                print(check.line())
            raise SystemExit(f"bev2pr export: {err}") from None
    for check in result.checks:
        print(check.line())
    print(f"wrote {result.out}/{', '.join(p.name for p in result.files.values())}, export.json "
          f"(input {result.meta['input_size']['width']}x{result.meta['input_size']['height']}, "
          f"descriptor {result.meta['descriptor']['dim']})")
    return 0


def _add_place_source(p) -> None:
    """The options that say where places come from (``bev2pr place build`` and ``add``)."""
    g = p.add_argument_group("places to add (default: --split of the checkpoint's own dataroot and index)")
    g.add_argument("--dataroot", help="nuScenes dataroot, real or synthetic (default: the checkpoint's data.dataroot)")
    g.add_argument("--index-dir", help="its index folder, `bev2pr index --out` (default: the checkpoint's "
                                       "data.index_dir); poses and query cameras come from it")
    g.add_argument("--version", help="table folder (default: the checkpoint's, else the index's)")
    g.add_argument("--split", default="test", help="the index split to add: train (less the validation scenes the "
                                                   "run carved from it), val (those), test, bev_only or all (default "
                                                   "test)")
    g.add_argument("--predictions", metavar="DIR", help="instead, the predictions/ folder of `bev2pr vpr predict` "
                                                        "(descriptors.npy + tokens.csv of that index)")
    g.add_argument("--images", metavar="DIR", help="instead, a folder of images with poses.csv: header "
                                                   "image,x,y,heading_deg (optional token, scene, location, "
                                                   "timestamp); image paths relative to DIR")
    g.add_argument("--camera", metavar="JSON", help="camera.json of the --images (needed by a model with the "
                                                    "structural stream): {\"width\", \"height\", "
                                                    "\"camera_intrinsic\" 3x3, \"rotation\" [w,x,y,z] camera → "
                                                    "vehicle, \"translation\" [x,y,z] m, z = 0 on the ground}")
    p.add_argument("--batch-size", type=_int(1, 4096), default=16, help="images per batch (default 16)")
    p.add_argument("--workers", type=_int(0, 256), default=0, help="DataLoader workers for index images (default 0)")
    p.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _place_source(args: argparse.Namespace):
    from bev2pr.place_build import PlaceSource, check_split

    if args.predictions and args.images:
        raise ValueError("give --predictions DIR or --images DIR, not both")
    if args.images and (args.dataroot or args.index_dir):
        raise ValueError("--images DIR adds a folder of images; --dataroot / --index-dir name an index source: give "
                         "one kind")
    if args.camera and not args.images:
        raise ValueError("--camera JSON is the camera of --images DIR; index images take theirs from the index")
    kind = "predictions" if args.predictions else "images" if args.images else "index"
    return PlaceSource(kind, args.dataroot, args.index_dir, args.version, check_split(args.split), args.predictions,
                       args.images, args.camera)


def _add_place(sub) -> None:
    p = sub.add_parser(
        "place",
        help="place database: build one from a Stage II model, add to it, describe it",
        description="A place database holds the descriptors of places (a split of a dataroot's index, a `bev2pr "
                    "vpr predict` output, or a folder of images with poses.csv), their tokens and poses, and a faiss "
                    "index, in one folder written atomically; `bev2pr query` searches it.",
    )
    cmds = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    b = cmds.add_parser("build", help="a new database of a model's descriptors",
                        description="Describe places with a Stage II checkpoint and write a new database folder: "
                                    "descriptors.npy, places.npy, index.faiss, manifest.json (model sha256, "
                                    "descriptor size, index type).")
    b.add_argument("--ckpt", required=True, help="Stage II checkpoint of `bev2pr vpr fit`")
    b.add_argument("--out", required=True, help="database folder: new or empty, or an earlier one with --overwrite")
    b.add_argument("--index-type", default="flat",
                   help="flat (exact, default), ivf<nlist>,flat, ivf<nlist>,pq<m> (re-ranked exactly) or hnsw<M>, "
                        "e.g. ivf1024,pq64 for a million places")
    b.add_argument("--nprobe", type=_int(1), default=None, help="IVF lists visited per query (default nlist/64)")
    b.add_argument("--ef-search", type=_int(1), default=None, help="HNSW search depth (default 64)")
    b.add_argument("--rerank", type=_int(1), default=None, help="IVF-PQ candidates re-ranked exactly (default 400)")
    b.add_argument("--overwrite", action="store_true", help="replace an existing --out that `bev2pr place` wrote")
    _add_place_source(b)
    a = cmds.add_parser("add", help="add places to a database (same model; written atomically)",
                        description="Describe more places with the database's model and add them; the folder is "
                                    "replaced atomically. Descriptors of another model are refused.")
    a.add_argument("--db", required=True, help="database folder of `bev2pr place build`")
    a.add_argument("--ckpt", help="the database's checkpoint (default: the path its manifest records; checked by "
                                  "its weights' sha256)")
    a.add_argument("--skip-existing", action="store_true", help="leave out places the database holds already "
                                                                "(otherwise an error)")
    _add_place_source(a)
    i = cmds.add_parser("info", help="what a database holds")
    i.add_argument("--db", required=True, help="database folder")
    i.add_argument("--json", action="store_true", help="print manifest.json")
    p.set_defaults(func=_run_place)


def _run_place(args: argparse.Namespace) -> int:
    import json

    from bev2pr.place import PlaceDatabase

    with _one_line_errors(f"place {args.action}"):
        if args.action == "info":
            db = PlaceDatabase.load(args.db)
            print(json.dumps(db.manifest, indent=1) if args.json else db.summary())
            return 0
        from bev2pr.place_build import add_to_database, build_database, check_index_type

        source = _place_source(args)
        if args.action == "build":
            db = build_database(args.out, args.ckpt, source, check_index_type(args.index_type), args.nprobe,
                                args.ef_search, args.rerank, args.overwrite, args.batch_size, args.workers,
                                args.device, progress=not args.no_progress)
            print(f"wrote {db.folder} ({len(db)} places, {db.dim}-d, index {db.index_type})")
        else:
            db, added = add_to_database(args.db, source, args.ckpt, args.skip_existing, args.batch_size,
                                        args.workers, args.device, progress=not args.no_progress)
            print(f"added {added} places to {db.folder} ({len(db)} in all)" if added else
                  f"nothing new to add; {db.folder} is unchanged ({len(db)} places)")
    return 0


def _add_query(sub) -> None:
    p = sub.add_parser(
        "query",
        help="the nearest places of query images in a place database",
        description="Describe each IMAGE with the database's model and print its k nearest places (distance, "
                    "pose, scene, token) as a table or JSON; optionally a picture of each query beside its matches "
                    "(green: the same place by the index's rule, red: not, grey: the query's pose is unknown). An "
                    "image of the database's dataroot (a path under it, or a sample token) takes its camera from the "
                    "index; any other image needs --camera-from or --camera when the model has the structural stream.",
    )
    p.add_argument("images", nargs="+", metavar="IMAGE", help="image file, or a sample token of the database's index")
    p.add_argument("--db", required=True, help="database folder of `bev2pr place build`")
    p.add_argument("-k", type=_int(1, 1000), default=5, help="places per query, 1 to 1000 (default 5)")
    p.add_argument("--json", action="store_true", help="print JSON instead of the table")
    p.add_argument("--picture", metavar="PNG", help="write the queries beside their matches to this PNG")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --picture")
    p.add_argument("--exclude-scene", action="store_true",
                   help="leave out the places of a query's own scene (queries of the database's index)")
    p.add_argument("--nprobe", type=_int(1), default=None, help="IVF lists visited (default: the database's)")
    p.add_argument("--ef-search", type=_int(1), default=None, help="HNSW search depth (default: the database's)")
    p.add_argument("--rerank", type=_int(1), default=None, help="IVF-PQ candidates re-ranked (default: the database's)")
    p.add_argument("--ckpt", help="the database's checkpoint (default: the path its manifest records)")
    p.add_argument("--camera-from", metavar="TOKEN", help="camera of a foreign image: that of this sample of the "
                                                          "database's index (same rig, same image size)")
    p.add_argument("--camera", metavar="JSON", help="camera of a foreign image as camera.json (see `bev2pr place "
                                                    "build --help`)")
    p.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    p.set_defaults(func=_run_query)


def _run_query(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from bev2pr.place import PlaceDatabase
    from bev2pr.place_build import format_results, query_database, query_picture, results_json

    with _one_line_errors("query"):
        if args.camera and args.camera_from:
            raise ValueError("give --camera-from TOKEN or --camera JSON, not both")
        if args.picture and Path(args.picture).exists() and not args.overwrite:
            raise FileExistsError(f"--picture {args.picture} exists; pass --overwrite to replace it")
        db = PlaceDatabase.load(args.db)
        results = query_database(db, args.images, args.k, args.ckpt, args.camera_from, args.camera, args.nprobe,
                                 args.ef_search, args.rerank, args.exclude_scene, args.device)
        print(json.dumps(results_json(db, results, args.k), indent=1) if args.json else format_results(results),
              end="\n" if args.json else "")
        if args.picture:
            query_picture(results, args.picture)
            if not args.json:
                print(f"wrote {args.picture}")
    return 0


LIGHTNING_COMMANDS = {"bev": "Stage I, the camera-to-BEV model: bev2pr bev {fit,validate,test,predict} --config …",
                      "vpr": "Stage II, the two-stream VPR network: bev2pr vpr {fit,validate,test,predict} --config …"}


def _format_warning(message, category, filename, lineno, line=None) -> str:
    return f"{category.__name__}: {message}\n"  # a command's user needs the message, not our source line


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``bev2pr ARGV``; Ctrl-C, SIGTERM and SIGHUP end it with one line and no traceback."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = argv[0] if argv and not argv[0].startswith("-") else ""
    warnings.formatwarning = _format_warning
    try:
        from bev2pr.utils.io import Terminated, terminate_as_exit
    except KeyboardInterrupt:
        print(f"bev2pr {command}: interrupted before it began", file=sys.stderr)
        return 130
    try:
        with terminate_as_exit():  # SIGTERM and SIGHUP run the same cleanup as Ctrl-C
            return _run(argv)
    except KeyboardInterrupt:
        print(f"bev2pr {command}: interrupted; nothing half-written was left behind", file=sys.stderr)
        return 130
    except Terminated as stop:
        print(f"bev2pr {command}: stopped by {stop.signal_name}; nothing half-written was left behind",
              file=sys.stderr)
        return stop.code


def _run(argv: list[str]) -> int:
    if argv and argv[0] in LIGHTNING_COMMANDS:
        from bev2pr.lightning_cli import run

        run(argv[0], argv[1:])
        return 0
    parser = argparse.ArgumentParser(prog="bev2pr", description="BEV-enhanced visual place recognition (BEV²PR).")
    parser.add_argument("--version", action="version", version=f"bev2pr {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _add_synth(sub)
    _add_index(sub)
    _add_configs(sub)
    _add_report(sub)
    _add_place(sub)
    _add_query(sub)
    _add_export(sub)
    for name, text in LIGHTNING_COMMANDS.items():
        sub.add_parser(name, help=text, add_help=False)  # handled above; listed for --help
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())

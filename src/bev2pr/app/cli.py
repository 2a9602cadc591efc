"""The ``bev2pr`` command: ``bev2pr synth …``, ``bev2pr index …``, ``bev2pr bev …`` (LightningCLI)."""
from __future__ import annotations

import argparse
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

from bev2pr import __version__
from bev2pr.app.arguments import float_in, image_size, int_in, one_line_errors
from bev2pr.app.eval_cli import add_eval
from bev2pr.app.place_cli import add_place, add_query


def _add_synth(sub) -> None:
    from bev2pr.synth.config import CAMERAS, LOCATIONS, KittiLayoutConfig, WorldConfig

    d, k = WorldConfig(), KittiLayoutConfig()
    p = sub.add_parser(
        "synth",
        help="generate the synthetic town as a nuScenes dataroot (or its drives as KITTI Odometry sequences)",
        description="Generate a procedural town in genuine nuScenes format (tables, map expansion, CAM_FRONT "
                    "JPEGs) under Day, Night, Day&Rain and Night&Rain; or, with --format kitti, long day drives "
                    "through a town in the KITTI Odometry layout (sequences/NN/image_2, calib.txt, times.txt, "
                    "poses/NN.txt) that come back over their own path after BEVPlace's split points. A test and "
                    "demo world, not real roads.",
    )
    p.add_argument("--out", help="dataroot to write: a new or empty folder, or an earlier `bev2pr synth` output "
                                 "with --overwrite")
    p.add_argument("--format", choices=("nuscenes", "kitti"), default="nuscenes",
                   help="nuscenes: a nuScenes dataroot (default); kitti: KITTI Odometry sequences")
    p.add_argument("--scenes", type=int_in(1, 10_000), default=None,
                   help=f"number of ~20 s scenes, 1 to 10000 (default {d.scenes}; with --conditions counts, their "
                        f"sum)")
    p.add_argument("--conditions", default=None, metavar="NAME=SHARE,…|NAME=COUNT,…",
                   help="the condition mix: shares summing to 1 (day=0.4,day_rain=0.2,night=0.25,night_rain=0.15) "
                        "or scene counts adding up to --scenes (day=20,day_rain=8,night=10,night_rain=10); unnamed "
                        "conditions get no scene, each named one at least 3 (train, the validation carve, test). "
                        "Default: the paper's Table 2 (Day 73.7 %%, Day&Rain 18.4 %%, Night 6.5 %%, Night&Rain "
                        "1.4 %%), at least 3 scenes of each from 12 scenes on")
    p.add_argument("--seed", type=int_in(0), default=None,
                   help=f"world seed, ≥ 0 (default {d.seed}; {k.seed} with --format kitti, another town)")
    p.add_argument("--image-size", type=image_size, default=None, metavar="WxH",
                   help=f"image size (default {d.image_size[0]}x{d.image_size[1]}; {k.image_size[0]}x"
                        f"{k.image_size[1]} with --format kitti or --camera kitti)")
    p.add_argument("--location", default=None,
                   help=f"nuScenes map name, one of: {', '.join(LOCATIONS)} (default {d.location}; {k.location} with "
                        f"--format kitti)")
    p.add_argument("--camera", choices=CAMERAS, default=d.camera,
                   help="nuscenes: CAM_FRONT's intrinsics and mount (default); kitti: KITTI 00's image_2, level and "
                        "1.65 m high (the town of the same seed, seen through KITTI's camera)")
    p.add_argument("--version", default=d.version, help=f"table folder name (default {d.version})")
    p.add_argument("--frames", type=int_in(2, 2_000), default=d.frames_per_scene,
                   help="keyframes per scene, 2 to 2000 (default 40 = 20 s)")
    p.add_argument("--sequences", nargs="+", default=list(k.sequences), metavar="NN",
                   help=f"--format kitti: the sequences to write (default {' '.join(k.sequences)})")
    p.add_argument("--sequence-frames", nargs="+", default=[], metavar="NN:FRAMES",
                   help="--format kitti: frames of a sequence (default KITTI's own: 00:4541 02:4661 05:2761 06:1101)")
    p.add_argument("--split-points", nargs="+", default=[], metavar="NN:FRAME",
                   help="--format kitti: a sequence's first query frame (default BEVPlace's: 00:3000 02:3400 05:1000 "
                        "06:600)")
    p.add_argument("--pitch", type=float_in(-30, 30), default=k.pitch_deg, metavar="DEG",
                   help="--format kitti: the camera pitched down by DEG degrees (default 0, level)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out that an earlier `bev2pr synth` wrote (and an existing --preview)")
    p.add_argument("--workers", type=int_in(1, 256), default=None, help="render processes, 1 to 256 (default: the "
                                                                      "cores, at most 8)")
    p.add_argument("--preview", metavar="PNG", help="also write a preview: one place in the four conditions "
                                                   "beside the top-down map")
    p.add_argument("--preview-width", type=int_in(64, 2048), default=480,
                   help="width of each preview tile (default 480)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_synth)


def _run_synth(args: argparse.Namespace) -> int:
    from bev2pr.synth.config import KittiLayoutConfig, WorldConfig
    from bev2pr.synth.generate import check_preview_path, generate_world, render_preview

    if args.format == "kitti":
        with one_line_errors("synth"):
            return _run_synth_kitti(args)
    if not args.out and not args.preview:
        raise SystemExit("bev2pr synth: give --out DIR (the dataroot to write), --preview PNG, or both")
    from bev2pr.synth.config import is_count_mix, parse_conditions
    from bev2pr.synth.drive import condition_counts

    kitti_only = [flag for flag, given in (("--sequences", args.sequences != list(KittiLayoutConfig().sequences)),
                                           ("--sequence-frames", args.sequence_frames),
                                           ("--split-points", args.split_points), ("--pitch", args.pitch != 0))
                  if given]
    if kitti_only:
        raise SystemExit(f"bev2pr synth: {', '.join(kitti_only)} belong to --format kitti (KITTI Odometry "
                         f"sequences); the nuScenes town takes --scenes and --frames")
    d = WorldConfig()
    size = args.image_size or ((1241, 376) if args.camera == "kitti" else d.image_size)
    with one_line_errors("synth"):
        mix = None if args.conditions is None else parse_conditions(args.conditions)
        scenes = args.scenes
        if scenes is None:  # counts alone say how many scenes
            counted = sum(mix.values()) if mix is not None and is_count_mix(mix) else 0
            scenes = counted or d.scenes
        cfg = WorldConfig(scenes=scenes, seed=d.seed if args.seed is None else args.seed, image_size=size,
                          location=args.location or d.location, version=args.version, frames_per_scene=args.frames,
                          camera=args.camera, conditions=mix)
        cfg.validate()
        if args.preview:
            check_preview_path(args.preview, args.overwrite)  # before minutes of rendering, not after
        if args.out:
            root = generate_world(args.out, cfg, overwrite=args.overwrite, workers=args.workers,
                                  progress=not args.no_progress)
            counts = condition_counts(cfg.scenes, cfg.conditions)
            print(f"wrote {root} (version {cfg.version}, location {cfg.location}, {cfg.scenes} scenes: "
                  f"{', '.join(f'{c} {k}' for c, k in counts.items())})")
        if args.preview:
            print(f"wrote {render_preview(args.preview, cfg, width=args.preview_width, overwrite=args.overwrite)}")
    return 0


def _run_synth_kitti(args: argparse.Namespace) -> int:
    from bev2pr.synth.config import KittiLayoutConfig, WorldConfig, parse_sequence_values
    from bev2pr.synth.kitti_format import generate_kitti_layout

    if not args.out:
        raise SystemExit("bev2pr synth --format kitti: give --out DIR (the KITTI Odometry folder to write)")
    if args.preview:
        raise SystemExit("bev2pr synth --format kitti: --preview is for the nuScenes town; look at "
                         "DIR/sequences/NN/image_2 instead")
    if args.camera != "nuscenes":
        raise SystemExit("bev2pr synth --format kitti: the KITTI layout always has KITTI's camera; --camera is for "
                         "the nuScenes town")
    w = WorldConfig()
    town_only = [flag for flag, given in (("--scenes", args.scenes is not None),
                                          ("--conditions", args.conditions is not None),
                                          ("--frames", args.frames != w.frames_per_scene),
                                          ("--version", args.version != w.version)) if given]
    if town_only:
        raise SystemExit(f"bev2pr synth --format kitti: {', '.join(town_only)} belong to the nuScenes town; a KITTI "
                         f"sequence takes --sequence-frames NN:N and --split-points NN:N")
    d = KittiLayoutConfig()
    sequences = tuple(f"{int(s):02d}" if str(s).isdigit() else str(s) for s in args.sequences)
    cfg = KittiLayoutConfig(seed=d.seed if args.seed is None else args.seed, location=args.location or d.location,
                            image_size=args.image_size or d.image_size, sequences=sequences,
                            frames=parse_sequence_values(args.sequence_frames, "--sequence-frames"),
                            split_points=parse_sequence_values(args.split_points, "--split-points"),
                            pitch_deg=args.pitch)
    cfg.validate()
    root = generate_kitti_layout(args.out, cfg, overwrite=args.overwrite, workers=args.workers,
                                 progress=not args.no_progress)
    frames = ", ".join(f"{s}: {cfg.frame_count(s)} frames, split {cfg.split_point(s)}" for s in cfg.sequences)
    print(f"wrote {root} (KITTI Odometry layout, town seed {cfg.seed} in {cfg.location}; {frames})")
    return 0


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
    p.add_argument("--dist", type=float_in(0, low_open=True), default=d.dist_m,
                   help=f"positive distance threshold, m, > 0 (default {d.dist_m})")
    p.add_argument("--angle", type=float_in(0, 180, low_open=True), default=d.angle_deg,
                   help=f"positive view-angle threshold, degrees in (0, 180] (default {d.angle_deg})")
    p.add_argument("--ahead", type=float_in(0), default=d.ahead_m,
                   help=f"image position ahead of the camera, m (default {d.ahead_m})")
    p.add_argument("--seed", type=int_in(0), default=d.seed, help=f"split seed, ≥ 0 (default {d.seed})")
    p.add_argument("--test-fraction", type=float_in(0, 1, low_open=True, high_open=True), default=d.test_fraction,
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
    with one_line_errors("index"):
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
    from bev2pr.app.config_files import copy_configs, list_configs

    with one_line_errors("configs"):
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
                   help="row names, one per RUN in order; runs of one name are one row, its seeds (default: "
                        "aggregator, w/o BEV or w/ BEV, and an own trunk or a Stage I of fewer classes)")
    p.add_argument("--stage1", metavar="RUN_OR_CKPT", nargs="+",
                   help="Stage I run folders (or checkpoints in their checkpoints/) with predictions/ of `bev2pr bev "
                        "predict` of the whole test split: the first draws its BEV predictions beside the ground "
                        "truth and gives the ceiling (its ground-truth rasters pooled), each gives the untrained "
                        "pooling of its maps")
    p.add_argument("--no-references", dest="references", action="store_false",
                   help="leave out the training-free references (the thumbnail, the map poolings, the ceiling, the "
                        "untrained ImageNet trunk)")
    p.add_argument("--claim", nargs="+", metavar="SUBSET@K=MEAN:STD", default=[],
                   help="claimed Δ (w/ − w/o BEV) to check, e.g. hard@1=23.5:6.0: results.md and the output give "
                        "the measured mean ± std over every pair of runs and whether it lies within the claim's std")
    p.add_argument("--queries", type=int_in(1, 8), default=2,
                   help="queries of each kind in retrieval_examples.png (BEV turns a miss into a hit, a hit into a "
                        "miss, a hit of both, a miss of both), 1 to 8 (default 2)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out that `bev2pr report` wrote")
    p.set_defaults(func=_run_report)


def _run_report(args: argparse.Namespace) -> int:
    from bev2pr.app.report import default_out, find_run, load_runs, write_report
    from bev2pr.app.report.tables import Claim
    from bev2pr.utils.io import check_output_dir

    with one_line_errors("report"):
        claims = [Claim.parse(c) for c in args.claim]
        first = find_run(args.runs[0])
        out = args.out or str(default_out(first))
        check_output_dir(out, "report", args.overwrite)  # before reading every run
        runs = load_runs(args.runs, args.names)
        write_report(runs, out, stage1=args.stage1, overwrite=args.overwrite, n_queries=args.queries,
                     references=args.references, claims=claims)
    text = (Path(out) / "results.md").read_text()
    print(text.split("\n![", 1)[0].split("# BEV²PR results\n", 1)[-1].strip())
    if args.stage1 is None:
        print("BEV predictions: skipped (no --stage1 run given)")
    print(f"wrote {out}/results.md, results.csv, recall_at_n.png, retrieval_examples.png"
          + (", bev_examples.png" if args.stage1 is not None else ""))
    return 0


EXPORT_FORMATS = ("torchscript", "onnx", "both")  # = bev2pr.app.export.EXPORT_FORMATS (importing it costs torch)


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
    p.add_argument("--input-size", type=image_size, default=None, metavar="WxH",
                   help="network input size (default: the training size recorded in the checkpoint, else 704x256)")
    p.add_argument("--batch", type=int_in(1, 256), default=3,
                   help="images in the check batch, 1 to 256 (default 3; the export is traced at 2)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out that `bev2pr export` wrote")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_export)


def _run_export(args: argparse.Namespace) -> int:
    from bev2pr.app.export import ExportCheckError, export_descriptor_model

    with one_line_errors("export"):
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
        from bev2pr.app.lightning_cli import run

        run(argv[0], argv[1:])
        return 0
    parser = argparse.ArgumentParser(prog="bev2pr", description="BEV-enhanced visual place recognition (BEV²PR).")
    parser.add_argument("--version", action="version", version=f"bev2pr {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _add_synth(sub)
    _add_index(sub)
    _add_configs(sub)
    _add_report(sub)
    add_place(sub)
    add_query(sub)
    add_eval(sub)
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

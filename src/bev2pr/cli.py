"""The ``bev2pr`` command: ``bev2pr synth …``, ``bev2pr index …``."""
from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from bev2pr import __version__


def _image_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"image size must be WIDTHxHEIGHT, e.g. 800x450; got {text!r}") from None
    return w, h


def _add_synth(sub) -> None:
    from bev2pr.synth.generate import WorldConfig
    from bev2pr.synth.nuscenes_format import LOCATIONS

    d = WorldConfig()
    p = sub.add_parser(
        "synth",
        help="generate the synthetic town as a nuScenes dataroot",
        description="Generate a procedural town in genuine nuScenes format (tables, map expansion, CAM_FRONT "
                    "JPEGs) under Day, Night, Day&Rain and Night&Rain. A test and demo world, not real roads.",
    )
    p.add_argument("--out", help="dataroot to write (refused if it exists and is not empty, unless --overwrite)")
    p.add_argument("--scenes", type=int, default=d.scenes, help=f"number of ~20 s scenes (default {d.scenes})")
    p.add_argument("--seed", type=int, default=d.seed, help=f"world seed (default {d.seed})")
    p.add_argument("--image-size", type=_image_size, default=d.image_size, metavar="WxH",
                   help="CAM_FRONT image size (default 800x450)")
    p.add_argument("--location", default=d.location,
                   help=f"nuScenes map name, one of: {', '.join(LOCATIONS)} (default {d.location})")
    p.add_argument("--version", default=d.version, help=f"table folder name (default {d.version})")
    p.add_argument("--frames", type=int, default=d.frames_per_scene, help="keyframes per scene (default 40 = 20 s)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    p.add_argument("--workers", type=int, default=None, help="render processes (default: all cores)")
    p.add_argument("--preview", metavar="PNG", help="also write a preview: one place in the four conditions "
                                                   "beside the top-down map")
    p.add_argument("--preview-width", type=int, default=480, help="width of each preview tile (default 480)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_synth)


def _run_synth(args: argparse.Namespace) -> int:
    from bev2pr.synth.generate import WorldConfig, generate_world, render_preview

    if not args.out and not args.preview:
        raise SystemExit("bev2pr synth: give --out DIR (the dataroot to write), --preview PNG, or both")
    cfg = WorldConfig(scenes=args.scenes, seed=args.seed, image_size=args.image_size, location=args.location,
                      version=args.version, frames_per_scene=args.frames)
    try:
        cfg.validate()
        if args.out:
            root = generate_world(args.out, cfg, overwrite=args.overwrite, workers=args.workers,
                                  progress=not args.no_progress)
            print(f"wrote {root} (version {cfg.version}, location {cfg.location}, {cfg.scenes} scenes)")
        if args.preview:
            print(f"wrote {render_preview(args.preview, cfg, width=args.preview_width)}")
    except (ValueError, FileExistsError) as err:
        raise SystemExit(f"bev2pr synth: {err}") from None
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
    p.add_argument("--dist", type=float, default=d.dist_m, help=f"positive distance threshold, m (default {d.dist_m})")
    p.add_argument("--angle", type=float, default=d.angle_deg,
                   help=f"positive view-angle threshold, degrees (default {d.angle_deg})")
    p.add_argument("--ahead", type=float, default=d.ahead_m,
                   help=f"image position ahead of the camera, m (default {d.ahead_m})")
    p.add_argument("--seed", type=int, default=d.seed, help=f"split seed (default {d.seed})")
    p.add_argument("--test-fraction", type=float, default=d.test_fraction,
                   help=f"fraction of each condition's scenes in test (default {d.test_fraction})")
    p.add_argument("--skip-image-check", action="store_true", help="do not check that every image file exists")
    p.set_defaults(func=_run_index)


def _run_index(args: argparse.Namespace) -> int:
    from bev2pr.data.index import IndexConfig, build_index
    from bev2pr.data.reading import DatasetError, read_front_camera

    cfg = IndexConfig(dist_m=args.dist, angle_deg=args.angle, ahead_m=args.ahead, seed=args.seed,
                      test_fraction=args.test_fraction)
    try:
        cfg.validate()
        samples = read_front_camera(args.dataroot, args.version)
        if not args.skip_image_check:
            samples.check_images()
        index = build_index(samples, cfg)
        out = index.save(args.out)
    except (DatasetError, ValueError) as err:
        raise SystemExit(f"bev2pr index: {err}") from None
    print(index.table2())
    print(f"wrote {out}/samples.csv, positives.csv, meta.json ({len(index)} samples, "
          f"{index.meta['positive_pairs']} positive pairs)")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bev2pr", description="BEV-enhanced visual place recognition (BEV²PR).")
    parser.add_argument("--version", action="version", version=f"bev2pr {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _add_synth(sub)
    _add_index(sub)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())

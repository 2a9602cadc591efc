"""``bev2pr eval``: its arguments and what it runs (the work is in :mod:`bev2pr.app.evaluate`, imported when the
command runs: ``bev2pr --help`` loads no torch)."""
from __future__ import annotations

import argparse
import os
from pathlib import Path

from bev2pr.app.arguments import check_device, float_in, int_in, one_line_errors
from bev2pr.errors import Bev2prError


def add_eval(sub) -> None:
    """Add ``bev2pr eval`` to the subcommands ``sub``."""
    p = sub.add_parser(
        "eval",
        help="recall@k of a Stage II model on your own database and query image folders",
        description="Describe every image of --database and --queries and rank the database for each query by "
                    "L2. Each folder holds images with a poses.csv (image,x,y in metres or image,lat,lon in "
                    "degrees, projected to one UTM zone; optional heading_deg and any other column), or images "
                    "whose names give their position as VPR-datasets-downloader formats public test sets "
                    "(@UTM_east@UTM_north@zone@letter@lat@lon@pano_id@tile@heading@…@.jpg; poses.csv wins where "
                    "both exist); --dataset ROOT takes that tool's ROOT/images/<split>/{database,queries}. A "
                    "positive is a database image within --radius metres (and --max-heading-deg). Prints recall@k "
                    "over the queries with a positive and counts those without (left out, as the KITTI protocol "
                    "does; VPR-methods-evaluation counts them as misses), and the images described per second; "
                    "writes results.json with the protocol, each folder's format, the counts, each query's outcome "
                    "and the checkpoint's sha256. A query never retrieves its own image file. A model with the "
                    "structural (BEV) stream needs the cameras (--camera); a visual-only one none.",
    )
    p.add_argument("--ckpt", required=True, help="Stage II checkpoint of `bev2pr vpr fit`")
    p.add_argument("--database", metavar="DIR", help="database images with poses.csv, or with positions in their "
                                                     "names (VPR-datasets-downloader)")
    p.add_argument("--queries", metavar="DIR", help="query images, as --database")
    p.add_argument("--dataset", metavar="ROOT", help="instead of --database and --queries: a VPR-datasets-downloader "
                                                     "dataset, ROOT/images/<split>/database and …/queries")
    p.add_argument("--split", default=None, help="the split of --dataset: a folder of ROOT/images (train, val, "
                                                 "test; default test)")
    p.add_argument("--radius", type=float_in(0, low_open=True), default=25.0,
                   help="largest distance of a positive, metres (default 25, as VPR-methods-evaluation)")
    p.add_argument("--max-heading-deg", type=float_in(0, 180), default=None,
                   help="largest angle between query and positive views, degrees (default: any); needs every "
                        "image's heading (heading_deg, or the names' heading field)")
    p.add_argument("--exclude-same-sequence", metavar="COLUMN", default=None,
                   help="a poses.csv column (e.g. sequence, scene): a query never ranks database images with its "
                        "value (VPR-NuScenes' consecutive-frame exclusion)")
    p.add_argument("--subsets", metavar="COLUMN", default=None,
                   help="a column of the queries' poses.csv (e.g. condition): recall by each of its values too")
    p.add_argument("-k", type=int_in(1, 1000), nargs="+", default=[1, 5, 10, 25], metavar="K",
                   help="recall@K to report (default 1 5 10 25; VPR-methods-evaluation's table: -k 1 5 10 20)")
    p.add_argument("--camera", metavar="JSON", help="camera.json of both folders (needed by a model with the "
                                                    "structural stream; default: each folder's camera.json, or a "
                                                    "camera column in its poses.csv; refused with such a column, "
                                                    "which would be ambiguous)")
    p.add_argument("--out", default="results.json", help="results file to write (default results.json)")
    p.add_argument("--picture", metavar="PNG", help="also draw eight queries beside their top five matches (a .png, "
                                                     "or another suffix cv2 writes; not the --out file)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out (and --picture)")
    p.add_argument("--batch-size", type=int_in(1, 4096), default=16, help="images per batch (default 16)")
    p.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_eval)


def _run_eval(args: argparse.Namespace) -> int:
    with one_line_errors("eval"):
        check_outputs(args.out, args.picture, args.overwrite)
        check_device(args.device)
        from bev2pr.app.evaluate import evaluate_folders, write_results
        from bev2pr.eval.radius import RadiusProtocol

        protocol = RadiusProtocol(args.radius, args.max_heading_deg, tuple(args.k))
        ev = evaluate_folders(args.ckpt, *_folders(args), protocol, args.exclude_same_sequence,
                              args.subsets, args.camera, args.batch_size, args.device, progress=not args.no_progress)
        print(ev.summary(), end="")
        print(f"wrote {write_results(ev, args.out)}")
        if args.picture:
            ev.picture(args.picture)
            print(f"wrote {args.picture}")
    return 0


def _folders(args: argparse.Namespace) -> tuple[str, str]:
    """The database and query folders: ``--database`` and ``--queries``, or those of ``--dataset`` (``--split``)."""
    if args.dataset is not None:
        if args.database is not None or args.queries is not None:
            raise Bev2prError("give --dataset ROOT or --database DIR --queries DIR, not both")
        from bev2pr.app.vpr_names import dataset_folders

        return dataset_folders(args.dataset, args.split or "test")
    if args.split is not None:
        raise Bev2prError("--split names a split of --dataset ROOT (ROOT/images/<split>/…); give --dataset too, or "
                          "drop --split")
    missing = [flag for flag, v in (("--database DIR", args.database), ("--queries DIR", args.queries)) if v is None]
    if missing:
        raise Bev2prError(f"give {' and '.join(missing)} (or --dataset ROOT, a VPR-datasets-downloader dataset)")
    return args.database, args.queries


def check_outputs(out: str, picture: str | None, overwrite: bool) -> None:
    """Refuse, before any work, an ``--out`` or ``--picture`` that could not be written: one path for both, a
    folder, an existing file without ``--overwrite``, a folder that does not let bev2pr create entries, and a
    ``--picture`` suffix cv2 writes no image as (all checked without writing anything)."""
    import cv2

    from bev2pr.utils.io import check_writable_parent

    if picture and (os.path.abspath(out) == os.path.abspath(picture) or (
            os.path.exists(out) and os.path.exists(picture) and os.path.samefile(out, picture))):
        raise Bev2prError(f"--out {out} and --picture {picture} are the same file: the picture would replace the "
                          f"results; give two names (e.g. --out results.json --picture eval.png)")
    for flag, path in (("--out", out), ("--picture", picture)):
        if not path:
            continue
        if Path(path).is_dir():
            example = Path(path) / ("results.json" if flag == "--out" else "eval.png")
            raise FileExistsError(f"{flag} {path} is a folder; give a file name (e.g. {flag} {example})")
        if Path(path).exists() and not overwrite:
            raise FileExistsError(f"{flag} {path} exists; pass --overwrite to replace it")
        check_writable_parent(Path(path), f"{flag} {path}")
    if picture and not cv2.haveImageWriter(picture):
        suffix = f"as {Path(picture).suffix}" if Path(picture).suffix else "without a suffix"
        raise Bev2prError(f"--picture {picture}: cv2 writes no image {suffix}; give a .png (or .jpg, .webp, .bmp, "
                          f".tif)")

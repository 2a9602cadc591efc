"""``bev2pr place build|add|info`` and ``bev2pr query``: their arguments and what they run (the work is in
:mod:`bev2pr.app.place`, imported when a command runs: ``bev2pr --help`` loads no torch)."""
from __future__ import annotations

import argparse
import json

from bev2pr.app.arguments import check_device, int_in, one_line_errors
from bev2pr.errors import Bev2prError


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
                                                   "image,x,y in metres (optional heading_deg, token, scene, "
                                                   "location, timestamp, camera); image paths relative to DIR; or, "
                                                   "without poses.csv, images named by VPR-datasets-downloader "
                                                   "(@UTM_east@UTM_north@…@.jpg: x,y = UTM east, north)")
    g.add_argument("--camera", metavar="JSON", help="camera.json of the --images (needed by a model with the "
                                                    "structural stream; default: DIR/camera.json, or a camera "
                                                    "column of poses.csv, not with --camera): {\"width\", "
                                                    "\"height\", "
                                                    "\"camera_intrinsic\" 3x3, \"rotation\" [w,x,y,z] camera → "
                                                    "vehicle, \"translation\" [x,y,z] m, z = 0 on the ground}")
    p.add_argument("--batch-size", type=int_in(1, 4096), default=16, help="images per batch (default 16)")
    p.add_argument("--workers", type=int_in(0, 256), default=0, help="DataLoader workers for index images (default 0)")
    p.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _place_source(args: argparse.Namespace):
    from bev2pr.app.place import PlaceSource, check_split

    if args.predictions and args.images:
        raise Bev2prError("give --predictions DIR or --images DIR, not both")
    if args.images and (args.dataroot or args.index_dir):
        raise Bev2prError("--images DIR adds a folder of images; --dataroot / --index-dir name an index source: give "
                          "one kind")
    if args.camera and not args.images:
        raise Bev2prError("--camera JSON is the camera of --images DIR; index images take theirs from the index")
    kind = "predictions" if args.predictions else "images" if args.images else "index"
    return PlaceSource(kind, args.dataroot, args.index_dir, args.version, check_split(args.split), args.predictions,
                       args.images, args.camera)


def add_place(sub) -> None:
    """Add ``bev2pr place build|add|info`` to the subcommands ``sub``."""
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
    b.add_argument("--nprobe", type=int_in(1), default=None, help="IVF lists visited per query (default nlist/64)")
    b.add_argument("--ef-search", type=int_in(1), default=None, help="HNSW search depth (default 64)")
    b.add_argument("--rerank", type=int_in(1), default=None, help="IVF-PQ candidates re-ranked exactly (default 400)")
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

    from bev2pr.place import PlaceDatabase

    with one_line_errors(f"place {args.action}"):
        if args.action == "info":
            db = PlaceDatabase.load(args.db)
            print(json.dumps(db.manifest, indent=1) if args.json else db.summary())
            return 0
        from bev2pr.app.place import add_to_database, build_database, check_index_type

        check_device(args.device)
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


def add_query(sub) -> None:
    """Add ``bev2pr query`` to the subcommands ``sub``."""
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
    p.add_argument("-k", type=int_in(1, 1000), default=5, help="places per query, 1 to 1000 (default 5)")
    p.add_argument("--json", action="store_true", help="print JSON instead of the table")
    p.add_argument("--picture", metavar="PNG", help="write the queries beside their matches to this PNG")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --picture")
    p.add_argument("--exclude-scene", action="store_true",
                   help="leave out the places of a query's own scene (queries of the database's index)")
    p.add_argument("--nprobe", type=int_in(1), default=None, help="IVF lists visited (default: the database's)")
    p.add_argument("--ef-search", type=int_in(1), default=None, help="HNSW search depth (default: the database's)")
    p.add_argument("--rerank", type=int_in(1), default=None,
                   help="IVF-PQ candidates re-ranked (default: the database's)")
    p.add_argument("--ckpt", help="the database's checkpoint (default: the path its manifest records)")
    p.add_argument("--camera-from", metavar="TOKEN", help="camera of a foreign image: that of this sample of the "
                                                          "database's index (same rig, same image size)")
    p.add_argument("--camera", metavar="JSON", help="camera of a foreign image as camera.json (see `bev2pr place "
                                                    "build --help`)")
    p.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    p.set_defaults(func=_run_query)


def _run_query(args: argparse.Namespace) -> int:
    from pathlib import Path

    from bev2pr.app.place import format_results, query_database, query_picture, results_json
    from bev2pr.place import PlaceDatabase

    with one_line_errors("query"):
        if args.camera and args.camera_from:
            raise Bev2prError("give --camera-from TOKEN or --camera JSON, not both")
        check_device(args.device)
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

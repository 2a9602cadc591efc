"""``bev2pr eval``: recall@k of a Stage II model on your own database and query folders.

Each folder holds images and a ``poses.csv`` (:mod:`bev2pr.app.poses`: ``x,y`` metres or ``lat,lon`` degrees,
projected to one UTM zone), or images whose names give their position, as VPR-datasets-downloader formats public test
sets (:mod:`bev2pr.app.vpr_names`: UTM east/north of one zone). Every image is described with the checkpoint
(:class:`~bev2pr.app.describe.ImageDescriber`; a structural model takes cameras from ``--camera``, each folder's
``camera.json`` or a ``camera`` column), and each query ranks the database by L2
(:func:`bev2pr.eval.radius.evaluate_by_radius`). A query never retrieves its own image file, and with
``--exclude-same-sequence COLUMN`` no database image of its own sequence.
"""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bev2pr import __version__
from bev2pr.app.describe import ImageDescriber
from bev2pr.app.images import CAMERA_JSON, folder_cameras, model_items, read_rgb
from bev2pr.app.poses import PosesError, PoseTable
from bev2pr.app.vpr_names import NamedPoseTable, check_headings, read_folder, to_metres_any
from bev2pr.eval.pictures import draw_retrievals, stack_rows
from bev2pr.eval.radius import (
    RadiusProtocol,
    RadiusResults,
    evaluate_by_radius,
    no_positive_error,
    radius_positives,
    recall_table,
)
from bev2pr.utils.io import write_image_atomic, write_text_atomic

RESULTS_FILE = "results.json"


@dataclass
class FolderEvaluation:
    """What ``bev2pr eval`` computed: the two tables, their descriptors, the results and the protocol."""

    database: PoseTable
    queries: PoseTable
    db_descriptors: np.ndarray
    q_descriptors: np.ndarray
    results: RadiusResults
    protocol: RadiusProtocol
    frame: dict
    exclude_same_sequence: str | None
    subsets: str | None
    describer: ImageDescriber
    #: Seconds spent describing the images of both folders (reading, transforming, the forward passes).
    describe_seconds: float = math.nan

    @property
    def images_per_second(self) -> float:
        """Images described per second (both folders)."""
        return (len(self.database) + len(self.queries)) / self.describe_seconds if self.describe_seconds > 0 \
            else math.nan

    def table(self) -> str:
        """The recall table (:func:`bev2pr.eval.radius.recall_table`)."""
        return recall_table(self.results, self.protocol)

    def summary(self) -> str:
        """One line on what was evaluated, the table, and a line on the images described per second."""
        where = self.frame.get("name") or ("UTM zone {zone}{hemisphere}".format(**self.frame)
                                           if self.frame["frame"] == "UTM" else "metres")
        excluded = f"; same-{self.exclude_same_sequence} images excluded" if self.exclude_same_sequence else ""
        head = (f"{len(self.queries)} queries of {self.queries.folder} against {len(self.database)} database images "
                f"of {self.database.folder}; positives within {self.protocol.radius_m:g} m ({where})"
                + (f" and {self.protocol.max_heading_deg:g}°" if self.protocol.max_heading_deg is not None else "")
                + excluded)
        speed = (f"described {len(self.database) + len(self.queries)} images in {self.describe_seconds:.1f} s: "
                 f"{self.images_per_second:.1f} images/s on {self.describer.device} (batch "
                 f"{self.describer.batch_size})")
        return head + "\n" + self.table() + "\n" + speed + "\n"

    def to_json(self) -> dict:
        """``results.json``: the protocol, the counts, recall, the subsets, each query's outcome and the
        checkpoint (path, file sha256, weights sha256)."""
        r = self.results
        top = min(5, r.ranked.shape[1])
        per_query = []
        for i, image in enumerate(self.queries.image):
            per_query.append({"image": image, "positives": int(r.positives[i]),
                              "first_positive_rank": None if r.first_hit[i] <= 0 else int(r.first_hit[i]),
                              "counted": bool(r.first_hit[i] >= 0),
                              "top": [self.database.image[j] for j in r.ranked[i, :top] if j >= 0]})
        return {
            "bev2pr": __version__, "command": "bev2pr eval",
            "checkpoint": self.describer.record,
            "protocol": {**self.protocol.record(), "frame": self.frame,
                         "exclude_same_sequence": self.exclude_same_sequence,
                         "excluded": f"the database images of the query's own {self.exclude_same_sequence!r}"
                                     if self.exclude_same_sequence else "the query's own image file"},
            "database": {"folder": str(self.database.folder.absolute()), "format": self.database.format,
                         "images": len(self.database)},
            "queries": {"folder": str(self.queries.folder.absolute()), "format": self.queries.format,
                        "images": len(self.queries), "counted": r.queries, "left_out": r.left_out},
            "recall": {f"recall@{k}": v for k, v in r.recall.items()},
            "subsets": None if self.subsets is None else {
                "column": self.subsets,
                "values": {name: {"queries": s["queries"], "left_out": s["left_out"],
                                  **{f"recall@{k}": v for k, v in s["recall"].items()}}
                           for name, s in r.subsets.items()}},
            "describing": {"seconds": self.describe_seconds, "images_per_second": self.images_per_second,
                           "device": self.describer.device, "batch_size": self.describer.batch_size},
            "per_query": per_query,
        }

    def picture(self, path: str | os.PathLike, n: int = 8, height: int = 96) -> np.ndarray:
        """``n`` counted queries, evenly spread, beside their first five matches (green: a positive, red: not);
        written as PNG to ``path``. Returns RGB ``(H, W, 3)`` uint8."""
        r = self.results
        counted = np.nonzero(r.first_hit >= 0)[0]
        pick = counted[np.linspace(0, len(counted) - 1, min(n, len(counted))).round().astype(int)]
        rows = []
        for i in dict.fromkeys(pick.tolist()):
            ranked = [j for j in r.ranked[i, :5] if j >= 0]
            hit_rank = r.first_hit[i]
            pos = set(r.pairs[r.pairs[:, 0] == i, 1].tolist())
            rows.append(draw_retrievals(read_rgb(self.queries.folder / self.queries.image[i], "query image"),
                                        [read_rgb(self.database.folder / self.database.image[j], "database image")
                                         for j in ranked], [j in pos for j in ranked],
                                        query_label=f"query (first hit #{hit_rank})" if hit_rank else "query (miss)",
                                        height=height))
        pic = stack_rows(rows)
        write_image_atomic(Path(path), np.ascontiguousarray(pic[..., ::-1]), strict=True)
        return pic


def _sequences(db: PoseTable, q: PoseTable, column: str | None) -> tuple[np.ndarray, np.ndarray]:
    """The labels a query's candidates are excluded by: ``column`` where given, else each image's own file (so that
    a query never retrieves itself when the two folders share images)."""
    if column is None:
        return (np.array([str((t.folder / p).resolve()) for p in t.image]) for t in (db, q))
    out = []
    for t, flag in ((db, "--database"), (q, "--queries")):
        values = t.column(column, f"--exclude-same-sequence of {flag}")
        empty = [i for i, v in enumerate(values) if not v]
        if empty:
            raise PosesError(f"{t.where(empty[0])}: {column} is empty; --exclude-same-sequence {column} needs "
                             f"every image's {column}")
        out.append(np.array(values))
    return out[0], out[1]


def evaluate_folders(checkpoint: str | os.PathLike, database: str | os.PathLike, queries: str | os.PathLike,
                     protocol: RadiusProtocol | None = None, exclude_same_sequence: str | None = None,
                     subsets: str | None = None, camera: str | os.PathLike | None = None, batch_size: int = 16,
                     device: str | None = None, progress: bool = True) -> FolderEvaluation:
    """``bev2pr eval`` (module doc); every input is checked before any image is described. ``protocol`` defaults to
    :class:`~bev2pr.eval.radius.RadiusProtocol` () (25 m, any heading, recall@1/5/10/25). Each folder is read by
    :func:`~bev2pr.app.vpr_names.read_folder` (its ``poses.csv``, else its file names).

    Raises:
        PosesError: a folder, ``poses.csv`` or file name that cannot be read, mixed units, formats or UTM zones, a
            column the options name that is missing, a missing heading with ``max_heading_deg``.
        ImageInputError: a camera that cannot be read or does not fit its images.
        CheckpointError: a checkpoint that is not a Stage II one.
        Bev2prError: no query with a positive.
    """
    protocol = protocol if protocol is not None else RadiusProtocol()
    db = read_folder(database, "--database", every_image=True)
    q = read_folder(queries, "--queries", every_image=True)
    (db_xy, q_xy), frame = to_metres_any([db, q])
    if protocol.max_heading_deg is not None:
        check_headings([db, q], ["--database", "--queries"])
    seq_db, seq_q = _sequences(db, q, exclude_same_sequence)
    labels = None
    if subsets is not None:
        labels = q.column(subsets, "--subsets")
        empty = [i for i, v in enumerate(labels) if not v]
        if empty:
            raise PosesError(f"{q.where(empty[0])}: {subsets} is empty; --subsets {subsets} needs every "
                             f"query's {subsets}")
    if not len(radius_positives(db_xy, q_xy, protocol, db.heading_deg, q.heading_deg, seq_db, seq_q)):
        raise no_positive_error(protocol, exclude_same_sequence is not None)  # before minutes of describing
    describer = ImageDescriber(checkpoint, device, batch_size, reader="eval")
    cams = {}
    if describer.structural:
        for t, flag in ((db, "--database"), (q, "--queries")):
            cams[flag] = folder_cameras(t, camera)
            if cams[flag] is None:
                column = "" if isinstance(t, NamedPoseTable) else " or a camera column in its poses.csv"
                raise PosesError(f"{describer.checkpoint} has the structural (BEV) stream, which needs each image's "
                                 f"camera, and {flag} {t.folder} has none: give --camera camera.json (for both "
                                 f"folders), or put a camera.json in the folder{column}; a camera.json holds the "
                                 f"camera's intrinsics and its pose above the ground: {CAMERA_JSON}. A visual-only "
                                 f"model needs no camera")
    desc = {}
    start = time.perf_counter()
    for t, flag in ((db, "--database"), (q, "--queries")):
        names = [str(t.folder / p) for p in t.image]
        desc[flag] = describer.embed(model_items(names, cams.get(flag), describer.transform, names), len(t),
                                     progress=progress, desc=f"bev2pr eval: describing {flag[2:]}")
    seconds = time.perf_counter() - start
    results = evaluate_by_radius(desc["--database"], desc["--queries"], db_xy, q_xy, protocol, db.heading_deg,
                                 q.heading_deg, seq_db, seq_q, labels)
    return FolderEvaluation(db, q, desc["--database"], desc["--queries"], results, protocol, frame,
                            exclude_same_sequence, subsets, describer, seconds)


def write_results(evaluation: FolderEvaluation, path: str | os.PathLike) -> Path:
    """Write :meth:`FolderEvaluation.to_json` to ``path`` atomically."""
    path = Path(path)
    write_text_atomic(path, json.dumps(evaluation.to_json(), indent=1) + "\n")
    return path

"""Recall@k of query images against a database by position: the GPS protocol of Pittsburgh, Tokyo 24/7, MSLS and
KITTI, for your own database and query folders (``bev2pr eval``).

A database image is a positive of a query when it lies within ``radius_m`` of it (planar metres, ≤) and, with
``max_heading_deg``, views within that angle of the query's heading (≤; both headings must be known). With
sequences, a query never ranks nor counts the database images of its own sequence (VPR-NuScenes' consecutive-frame
exclusion). Queries without a positive are left out and counted, as the KITTI protocol does. Ranking is exact L2
(faiss), through :class:`~bev2pr.eval.RecallAtK` with a database mask: the numbers ``bev2pr vpr test`` gives where
the two protocols coincide.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from bev2pr.errors import Bev2prError
from bev2pr.eval.recall import RecallAtK, RetrievalGroundTruth
from bev2pr.protocol import angle_between

#: recall@k reported by default (Pittsburgh / MSLS / KITTI tables).
DEFAULT_K = (1, 5, 10, 25)


@dataclass(frozen=True)
class RadiusProtocol:
    """Who is a positive of whom (module doc).

    Attributes:
        radius_m: the largest distance of a positive, metres (default 25, as Pittsburgh and Tokyo 24/7).
        max_heading_deg: the largest angle between the two views, degrees; ``None``: any.
        k: the recall@k to report.
    """

    radius_m: float = 25.0
    max_heading_deg: float | None = None
    k: tuple[int, ...] = DEFAULT_K

    def __post_init__(self) -> None:
        if isinstance(self.radius_m, bool) or not isinstance(self.radius_m, (int, float)) or \
                not 0 < self.radius_m < float("inf"):
            raise Bev2prError(f"radius_m must be a positive number of metres, e.g. 25; got {self.radius_m!r}")
        h = self.max_heading_deg
        if h is not None and (isinstance(h, bool) or not isinstance(h, (int, float)) or not 0 <= h <= 180):
            raise Bev2prError(f"max_heading_deg must be an angle in [0, 180] degrees or None, got {h!r}")
        ks = tuple(self.k)
        if not ks or any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1 for v in ks):
            raise Bev2prError(f"k must be positive integers, e.g. (1, 5, 10, 25); got {self.k!r}")
        object.__setattr__(self, "k", tuple(sorted({int(v) for v in ks})))

    def record(self) -> dict:
        """The protocol in words and numbers, for a results file."""
        return {"positive": f"a database image within {self.radius_m:g} m of the query (planar, ≤)"
                            + (f" viewing within {self.max_heading_deg:g}° of it" if self.max_heading_deg is not None
                               else ""),
                "radius_m": float(self.radius_m), "max_heading_deg": self.max_heading_deg, "k": list(self.k),
                "ranking": "exact L2 over the database (faiss IndexFlatL2)",
                "queries_without_positive": "left out of recall, and counted"}


def radius_positives(db_xy: np.ndarray, q_xy: np.ndarray, protocol: RadiusProtocol,
                     db_heading_deg: np.ndarray | None = None, q_heading_deg: np.ndarray | None = None,
                     db_sequence: np.ndarray | None = None, q_sequence: np.ndarray | None = None) -> np.ndarray:
    """``(P, 2)`` int64 ``(query row, database row)`` pairs that are positives (module doc), sorted.

    Args:
        db_xy, q_xy: ``(N, 2)``, ``(Q, 2)`` planar positions, metres, in one frame.
        db_heading_deg, q_heading_deg: ``(N,)``, ``(Q,)`` view directions, degrees (NaN: unknown); needed with
            ``max_heading_deg``.
        db_sequence, q_sequence: ``(N,)``, ``(Q,)`` labels; pairs of one label are no positives.
    """
    from scipy.spatial import cKDTree

    db_xy, q_xy = np.asarray(db_xy, np.float64).reshape(-1, 2), np.asarray(q_xy, np.float64).reshape(-1, 2)
    if not len(db_xy) or not len(q_xy):
        return np.zeros((0, 2), np.int64)
    near = cKDTree(db_xy).query_ball_point(q_xy, r=protocol.radius_m)
    counts = np.array([len(n) for n in near], np.int64)
    q = np.repeat(np.arange(len(q_xy), dtype=np.int64), counts)
    d = np.concatenate([np.asarray(n, np.int64) for n in near]) if counts.sum() else np.zeros(0, np.int64)
    keep = np.linalg.norm(q_xy[q] - db_xy[d], axis=1) <= protocol.radius_m  # the tree's bound, exactly
    if protocol.max_heading_deg is not None:
        if db_heading_deg is None or q_heading_deg is None:
            raise Bev2prError("max_heading_deg needs the headings of the database and the queries")
        a = np.deg2rad(np.asarray(q_heading_deg, np.float64)[q])
        b = np.deg2rad(np.asarray(db_heading_deg, np.float64)[d])
        keep &= np.isfinite(a) & np.isfinite(b)
        keep &= np.rad2deg(angle_between(np.nan_to_num(a), np.nan_to_num(b))) <= protocol.max_heading_deg + 1e-9
    if db_sequence is not None and q_sequence is not None:
        keep &= np.asarray(q_sequence)[q] != np.asarray(db_sequence)[d]
    pairs = np.stack([q[keep], d[keep]], axis=1)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


def no_positive_error(protocol: RadiusProtocol, sequences: bool) -> Bev2prError:
    """The error of a query set none of whose queries has a positive (recall undefined)."""
    return Bev2prError(f"no query has a database image within {protocol.radius_m:g} m"
                       + (f" and {protocol.max_heading_deg:g}°" if protocol.max_heading_deg is not None else "")
                       + (" outside its own sequence" if sequences else "")
                       + ": recall is undefined; check that both folders' poses are in one frame and units, "
                         "or widen --radius")


@dataclass
class RadiusResults:
    """What :func:`evaluate_by_radius` found.

    Attributes:
        recall: ``{k: recall@k}``, percent, over the queries with a positive.
        queries: queries with a positive (counted). left_out: queries without one (not counted).
        pairs: ``(P, 2)`` the positives, ``(query row, database row)`` (:func:`radius_positives`).
        positives: ``(Q,)`` positives of each query. first_hit: ``(Q,)`` 1-based rank of each query's first positive
            within the first ``max(k)`` (0: none there; -1: the query was left out).
        ranked: ``(Q, max(k))`` database rows ranked for each query, nearest first (-1 past the end or left out).
        subsets: ``{name: {"queries", "left_out", "recall": {k: …}}}`` per subset label, in order of appearance.
    """

    recall: dict[int, float]
    queries: int
    left_out: int
    pairs: np.ndarray
    positives: np.ndarray
    first_hit: np.ndarray
    ranked: np.ndarray
    subsets: dict[str, dict] = field(default_factory=dict)


def _recall(first_hit: np.ndarray, ks: Sequence[int]) -> dict[int, float]:
    counted = first_hit >= 0
    return {k: (100.0 * float(((first_hit[counted] >= 1) & (first_hit[counted] <= k)).mean()) if counted.any()
                else float("nan")) for k in ks}


def evaluate_by_radius(db_descriptors: np.ndarray, q_descriptors: np.ndarray, db_xy: np.ndarray, q_xy: np.ndarray,
                       protocol: RadiusProtocol | None = None, db_heading_deg: np.ndarray | None = None,
                       q_heading_deg: np.ndarray | None = None, db_sequence: Sequence | None = None,
                       q_sequence: Sequence | None = None, q_subset: Sequence[str] | None = None) -> RadiusResults:
    """Recall@k of queries against a database (module doc).

    Args:
        db_descriptors, q_descriptors: ``(N, D)``, ``(Q, D)`` float descriptors.
        protocol: who is a positive (default :class:`RadiusProtocol` (): 25 m, any heading).
        db_xy, q_xy, db_heading_deg, q_heading_deg: positions (metres, one frame) and headings (degrees), see
            :func:`radius_positives`.
        db_sequence, q_sequence: labels (any hashable values, compared across the two); a query never ranks the
            database images of its own label. ``None``: nothing excluded.
        q_subset: ``(Q,)`` labels to report recall by as well (e.g. the condition of each query).

    Raises:
        Bev2prError: mismatched lengths, or no query with a positive (recall undefined: the message says what to
            check).
    """
    protocol = protocol if protocol is not None else RadiusProtocol()
    db_d = np.asarray(db_descriptors, np.float32)
    q_d = np.asarray(q_descriptors, np.float32)
    n, nq = len(db_d), len(q_d)
    for name, v, want in (("db_xy", db_xy, n), ("q_xy", q_xy, nq), ("db_heading_deg", db_heading_deg, n),
                          ("q_heading_deg", q_heading_deg, nq), ("db_sequence", db_sequence, n),
                          ("q_sequence", q_sequence, nq), ("q_subset", q_subset, nq)):
        if v is not None and len(v) != want:
            raise Bev2prError(f"{name} has {len(v)} entries for {want} descriptors: one per image")
    if db_d.ndim != 2 or q_d.ndim != 2 or db_d.shape[1] != q_d.shape[1] or not n or not nq:
        raise Bev2prError(f"descriptors must be (N, D) and (Q, D) with N, Q ≥ 1 and one D; got {db_d.shape} and "
                          f"{q_d.shape}")
    if (db_sequence is None) != (q_sequence is None):
        raise Bev2prError("give the sequences of both the database and the queries, or of neither")
    # Samples 0..n-1 are the database, n..n+nq-1 the queries; a sequence is a "scene" of RecallAtK.
    if db_sequence is not None:
        _, scene = np.unique(np.asarray([*map(str, db_sequence), *map(str, q_sequence)]), return_inverse=True)
    else:
        scene = np.arange(n + nq)
    seq_db = None if db_sequence is None else scene[:n]
    seq_q = None if q_sequence is None else scene[n:]
    pairs = radius_positives(db_xy, q_xy, protocol, db_heading_deg, q_heading_deg, seq_db, seq_q)
    positives = np.bincount(pairs[:, 0], minlength=nq) if len(pairs) else np.zeros(nq, np.int64)
    if not len(pairs):
        raise no_positive_error(protocol, db_sequence is not None)
    database = np.zeros(n + nq, bool)
    database[:n] = True
    gt = RetrievalGroundTruth(scene=scene.astype(np.int64), split=np.zeros(n + nq, np.int64),
                              difficulty=np.full(n + nq, "none"), positives=np.stack([pairs[:, 0] + n, pairs[:, 1]], 1),
                              database=database)
    kmax = protocol.k[-1]
    metric = RecallAtK(gt, k=protocol.k)
    metric.update(torch.from_numpy(np.concatenate([db_d, q_d])), torch.arange(n + nq))
    r = metric.rankings(kmax)
    rows = r.query - n
    first_hit = np.full(nq, -1, np.int64)
    hits = r.hits[:, :kmax]
    first_hit[rows] = np.where(hits.any(axis=1), hits.argmax(axis=1) + 1, 0)
    ranked = np.full((nq, kmax), -1, np.int64)
    ranked[rows, :r.ranked.shape[1]] = r.ranked[:, :kmax]
    out = RadiusResults(_recall(first_hit, protocol.k), int((first_hit >= 0).sum()), int((first_hit < 0).sum()),
                        pairs, positives, first_hit, ranked)
    if q_subset is not None:
        labels = np.asarray([str(v) for v in q_subset])
        for name in dict.fromkeys(labels.tolist()):
            m = labels == name
            out.subsets[name] = {"queries": int((first_hit[m] >= 0).sum()), "left_out": int((first_hit[m] < 0).sum()),
                                 "recall": _recall(first_hit[m], protocol.k)}
    return out


def recall_table(results: RadiusResults, protocol: RadiusProtocol) -> str:
    """A Markdown table: one row for all queries and one per subset; columns R@k (percent), queries, left out."""
    head = "| queries | " + " | ".join(f"R@{k}" for k in protocol.k) + " | counted | left out (no positive) |"
    lines = [head, "|---" * (len(protocol.k) + 3) + "|"]

    def row(name: str, recall: dict, counted: int, left: int) -> str:
        cells = ["–" if not np.isfinite(recall[k]) else f"{recall[k]:.1f}" for k in protocol.k]
        return f"| {name} | " + " | ".join(cells) + f" | {counted} | {left} |"

    lines.append(row("all", results.recall, results.queries, results.left_out))
    for name, s in results.subsets.items():
        lines.append(row(name, s["recall"], s["queries"], s["left_out"]))
    return "\n".join(lines)

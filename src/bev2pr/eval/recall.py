"""Recall@k for place recognition with the consecutive-frame exclusion of VPR-NuScenes (paper §IV-B)."""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

from bev2pr.errors import Bev2prError
from bev2pr.protocol import CONDITIONS, DIFFICULTIES, difficulties_from_pairs


@dataclass
class RetrievalGroundTruth:
    """What recall needs about every sample, indexed by the integer sample id used in ``update``.

    Attributes:
        scene: ``(N,)`` int scene id; frames of the query's own scene are never ranked.
        split: ``(N,)`` int split id; a query ranks only samples of its own split.
        difficulty: ``(N,)`` str in ``easy``, ``semi_hard``, ``hard``, ``none``.
        positives: ``(P, 2)`` int (query id, positive id).
        condition: optional ``(N,)`` str (``day``, ``night``, ``day_rain``, ``night_rain``); when given,
            a query's subset is recomputed from its *evaluated* positives (Table 1), so evaluating part of
            a split never files a query under a difficulty that only unevaluated positives give it.
        database: optional ``(N,)`` bool, for a database / query protocol (KITTI, BEVPlace's split): a
            query ranks only the database samples of its split, and only samples outside the database
            can be queries; every positive must then pair a non-database query with a database sample.
            ``None``: every evaluated sample is a candidate of every other (VPR-NuScenes).
        query: optional ``(N,)`` bool: only these samples may be queries; the others are ranked as candidates
            of their split but never ask (e.g. validation queries searching the training samples too).
            ``None``: every sample with an evaluated positive asks.
        group: optional ``(N,)`` str, e.g. the KITTI sequence (``seq00``): recall is also reported per
            group (``<group>/recall@k``) and as the unweighted mean over the groups (``mean/recall@k``).
            A group name holds no ``/`` and is none of ``mean``, ``easy``, ``semi_hard``, ``hard``.

    Difficulty subsets (``easy/recall@k``, …) are reported when the ground truth knows difficulties
    (``condition`` given, or some ``difficulty`` other than ``none``); a protocol without them
    (KITTI) passes ``difficulty`` all ``none``.
    """

    scene: np.ndarray
    split: np.ndarray
    difficulty: np.ndarray
    positives: np.ndarray
    condition: np.ndarray | None = None
    database: np.ndarray | None = None
    group: np.ndarray | None = None
    query: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.scene)
        for name in ("split", "difficulty", "condition", "database", "group", "query"):
            v = getattr(self, name)
            if v is not None and len(v) != n:
                raise Bev2prError(f"RetrievalGroundTruth.{name} has {len(v)} entries but scene has {n}: one per sample")
        for name, valid in (("difficulty", (*DIFFICULTIES, "none")), ("condition", CONDITIONS)):
            v = getattr(self, name)
            if v is not None:
                bad = sorted(set(np.asarray(v).astype(str)) - set(valid))
                if bad:
                    raise Bev2prError(f"RetrievalGroundTruth.{name} holds {', '.join(map(repr, bad[:3]))}; valid: "
                                      f"{', '.join(valid)}")
        pos = np.asarray(self.positives)
        if pos.size and (pos.ndim != 2 or pos.shape[1] != 2 or not np.issubdtype(pos.dtype, np.integer)):
            raise Bev2prError(f"RetrievalGroundTruth.positives must be (P, 2) integer sample ids, got {pos.dtype} "
                              f"{pos.shape}")
        if pos.size and (pos.min() < 0 or pos.max() >= n):
            raise Bev2prError(f"RetrievalGroundTruth.positives name sample ids outside [0, {n})")
        if self.database is not None:
            db = np.asarray(self.database)
            if db.dtype != bool:
                raise Bev2prError(f"RetrievalGroundTruth.database must be a (N,) bool mask (True: a database sample), "
                                  f"got {db.dtype}")
            if pos.size and (not db[pos[:, 1]].all() or db[pos[:, 0]].any()):
                bad = pos[np.argmax(~db[pos[:, 1]] | db[pos[:, 0]])]
                raise Bev2prError(f"RetrievalGroundTruth.positives must pair a query outside the database with a "
                                  f"database sample; ({bad[0]}, {bad[1]}) does not")
        if self.query is not None and np.asarray(self.query).dtype != bool:
            raise Bev2prError(f"RetrievalGroundTruth.query must be a (N,) bool mask (True: may be a query), got "
                              f"{np.asarray(self.query).dtype}")
        if self.group is not None:
            names = sorted(set(np.asarray(self.group).astype(str)))
            bad = [g for g in names if "/" in g or not g or g in ("mean", *DIFFICULTIES)]
            if bad:
                raise Bev2prError(f"RetrievalGroundTruth.group holds {bad[0]!r}: a group name must be non-empty, "
                                  f"hold no '/' and be none of mean, {', '.join(DIFFICULTIES)} (e.g. seq00)")
        if pos.size:
            same = np.asarray(self.scene)[pos[:, 0]] == np.asarray(self.scene)[pos[:, 1]]
            if same.any():
                q, p = pos[np.argmax(same)]
                raise Bev2prError(f"RetrievalGroundTruth.positives pair samples of one scene (e.g. {q} and {p}): "
                                  f"frames of the query's own scene are excluded from its ranking, so such a "
                                  f"positive could never be found")

    @classmethod
    def from_index(cls, index, split: np.ndarray | None = None,
                   queries: np.ndarray | None = None) -> RetrievalGroundTruth:
        """From a :class:`bev2pr.data.index.VPRIndex` (ids = its row numbers).

        ``split``: ``(N,)`` split labels to use instead of the index's (e.g. with a validation split carved
        from train); a query ranks only the samples of its own split. ``queries``: the ``query`` mask.
        """
        _, split = np.unique(index["split"] if split is None else split, return_inverse=True)
        return cls(index.scene_ids(), split.astype(np.int64), np.asarray(index["difficulty"]).astype(str),
                   np.asarray(index.positives, dtype=np.int64).reshape(-1, 2),
                   np.asarray(index["condition"]).astype(str),
                   query=None if queries is None else np.asarray(queries, bool))

    def __len__(self) -> int:
        return len(self.scene)


def _search(db: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
    """Indices ``(Q, min(k, len(db)))`` into ``db`` of the nearest neighbours (L2), nearest first."""
    import faiss

    index = faiss.IndexFlatL2(db.shape[1])
    index.add(np.ascontiguousarray(db, dtype=np.float32))
    _, nn = index.search(np.ascontiguousarray(queries, dtype=np.float32), min(k, len(db)))
    return nn


@dataclass(frozen=True)
class Rankings:
    """Ranked retrievals of every query (rows in one order), see :meth:`RecallAtK.rankings`.

    Attributes:
        query: ``(Q,)`` sample ids of the queries.
        ranked: ``(Q, k)`` sample ids of their first k candidates, nearest first (``-1`` past the end).
        hits: ``(Q, k)`` whether each candidate is a positive of its query.
        difficulty: ``(Q,)`` each query's difficulty (``easy`` / ``semi_hard`` / ``hard``).
    """

    query: np.ndarray
    ranked: np.ndarray
    hits: np.ndarray
    difficulty: np.ndarray

    def recall_at(self, n: int, subset: str | None = None) -> float:
        """Recall@n in percent over all queries or one difficulty (NaN without queries)."""
        found = self.hits[:, :max(n, 0)].any(axis=1)
        m = np.ones(len(self.query), bool) if subset is None else self.difficulty == subset
        return 100.0 * float(found[m].mean()) if m.any() else float("nan")


class RecallAtK(Metric):
    """Recall@k in percent, for all queries and the Easy / Semi-Hard / Hard subsets.

    ``update(descriptors, ids)`` collects ``(B, D)`` descriptors and ``(B,)`` integer sample ids (rows of
    the :class:`RetrievalGroundTruth`). ``compute()`` ranks, for every query, all *other* evaluated
    samples of its split by L2 distance (faiss, exact), removes the query and every frame of its own
    scene from the ranking (consecutive-frame exclusion), and counts a success at k when any of the
    first k is a positive.

    A sample is a query only if at least one of its positives was evaluated; samples without a
    positive are not counted (they still serve as database entries). Under DDP the states are
    gathered with ``cat``; ids seen twice (sampler padding) count once.

    Returns ``{"recall@k": …, "<subset>/recall@k": …, "balanced/recall@k": …, "queries": …,
    "<subset>/queries": …}``; a subset without queries gives NaN; ``balanced`` (with the subsets) is the
    unweighted mean over the subsets that have queries: a model-selection score that sees the hard queries
    however few they are. Raises ``ValueError`` if no evaluated sample has a positive.

    With a ``database`` mask in the ground truth a query ranks only the evaluated database samples of its
    split, and ``left_out`` counts the samples outside the database that were no query; with ``group``,
    ``<group>/recall@k``, ``<group>/queries`` (, ``<group>/left_out``) and ``mean/recall@k``, the unweighted
    mean over the groups with queries (:func:`group_table` prints them as the paper's Table 6).
    """

    full_state_update = False
    is_differentiable = False
    higher_is_better = True

    def __init__(self, ground_truth: RetrievalGroundTruth, k: Sequence[int] = (1, 5, 10), **kwargs) -> None:
        super().__init__(**kwargs)
        if not isinstance(ground_truth, RetrievalGroundTruth):
            if not all(hasattr(ground_truth, a) for a in ("positives", "scene_ids", "__getitem__")):
                raise TypeError(f"RecallAtK needs a RetrievalGroundTruth or a VPRIndex, got "
                                f"{type(ground_truth).__name__}")
            ground_truth = RetrievalGroundTruth.from_index(ground_truth)
        self.gt = ground_truth
        ks = (k,) if isinstance(k, (int, np.integer)) else tuple(k)
        if not ks or any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1 for v in ks):
            raise Bev2prError(f"k must be positive integers, e.g. (1, 5, 10); got {k!r}")
        self.k = tuple(sorted({int(v) for v in ks}))
        self._dim: int | None = None  # descriptor length, fixed by the first update
        n = len(ground_truth)
        pos = np.asarray(ground_truth.positives, dtype=np.int64).reshape(-1, 2)
        self._pos_codes = np.unique(pos[:, 0] * n + pos[:, 1])
        self.add_state("descriptors", default=[], dist_reduce_fx="cat")
        self.add_state("ids", default=[], dist_reduce_fx="cat")

    def update(self, descriptors: Tensor, ids: Tensor) -> None:
        """Collect ``(B, D)`` floating-point descriptors of the samples with integer ids ``(B,)``.

        Raises:
            TypeError: non-tensor input, descriptors that are not floating point, ids that are not integers.
            ValueError: shapes that do not match, ids out of range, or any NaN / infinite descriptor value
                (a diverged model or a broken checkpoint would otherwise give a meaningless recall).
        """
        if not isinstance(descriptors, Tensor) or not isinstance(ids, Tensor):
            raise TypeError(f"update expects tensors, got {type(descriptors).__name__} and {type(ids).__name__}")
        if not descriptors.is_floating_point():
            raise TypeError(f"descriptors must be floating point, got {descriptors.dtype}")
        if ids.is_floating_point() or ids.is_complex() or ids.dtype == torch.bool:
            raise TypeError(f"ids must be an integer tensor (sample ids, e.g. batch['id']), got {ids.dtype}")
        if descriptors.ndim != 2 or ids.ndim != 1 or len(descriptors) != len(ids):
            raise Bev2prError(f"update expects descriptors (B, D) and ids (B,), got {tuple(descriptors.shape)} "
                              f"and {tuple(ids.shape)}")
        if descriptors.shape[1] == 0 or (self._dim is not None and descriptors.shape[1] != self._dim):
            raise Bev2prError(f"descriptors must keep one positive length D across updates; got D = "
                              f"{descriptors.shape[1]}" + (f" after D = {self._dim}" if self._dim is not None else ""))
        finite = torch.isfinite(descriptors)
        if not bool(finite.all()):
            bad_rows = (~finite).any(dim=1)
            first = ids[bad_rows][:5].tolist()
            raise Bev2prError(f"descriptors hold {int((~finite).sum())} NaN or infinite values in "
                              f"{int(bad_rows.sum())} "
                              f"of {len(ids)} rows (sample ids {first}{'…' if int(bad_rows.sum()) > 5 else ''}); "
                              f"recall of such descriptors is meaningless: check the model (diverged training? "
                              f"a broken checkpoint?)")
        if len(ids) and (int(ids.min()) < 0 or int(ids.max()) >= len(self.gt)):
            raise Bev2prError(f"sample ids must lie in [0, {len(self.gt)}), got {int(ids.min())}..{int(ids.max())}")
        self._dim = int(descriptors.shape[1])
        self.descriptors.append(descriptors.detach().float())
        self.ids.append(ids.detach().long())

    def reset(self) -> None:
        super().reset()
        self._dim = None

    def compute(self) -> dict[str, Tensor]:
        if isinstance(self.ids, list) and not self.ids:  # after a DDP sync the state is one tensor
            raise Bev2prError("RecallAtK.compute() called before any update()")
        desc = dim_zero_cat(self.descriptors).cpu().numpy().astype(np.float32)
        ids = dim_zero_cat(self.ids).cpu().numpy().astype(np.int64)
        ids, first = np.unique(ids, return_index=True)
        desc = desc[first]
        return {k: torch.tensor(v, dtype=torch.float64) for k, v in self._recall(desc, ids).items()}

    def _is_pos(self, q: np.ndarray, c: np.ndarray) -> np.ndarray:
        codes = q * len(self.gt) + c
        at = np.searchsorted(self._pos_codes, codes)
        at = np.minimum(at, max(len(self._pos_codes) - 1, 0))
        return (self._pos_codes[at] == codes) if len(self._pos_codes) else np.zeros(codes.shape, bool)

    def rankings(self, k: int | None = None) -> Rankings:
        """The ranked lists behind :meth:`compute`: for every query, its first ``k`` (default: the largest
        k) candidates after the same-scene exclusion, whether each is a positive, and the query's difficulty.
        For pictures of retrieval results and for curves (recall@N for every N ≤ k)."""
        if isinstance(self.ids, list) and not self.ids:
            raise Bev2prError("RecallAtK.rankings() called before any update()")
        desc = dim_zero_cat(self.descriptors).cpu().numpy().astype(np.float32)
        ids = dim_zero_cat(self.ids).cpu().numpy().astype(np.int64)
        ids, first = np.unique(ids, return_index=True)
        return self._rank(desc[first], ids, self.k[-1] if k is None else int(k))

    def _rank(self, desc: np.ndarray, ids: np.ndarray, k: int) -> Rankings:
        gt = self.gt
        # A ranking never holds more than the evaluated samples: recall@k for a larger k is recall@(all).
        kmax = min(k, len(ids))
        q_all: list[np.ndarray] = []
        ranked_all: list[np.ndarray] = []
        hits_all: list[np.ndarray] = []
        diff_all: list[np.ndarray] = []
        evaluated = np.zeros(len(gt), bool)
        evaluated[ids] = True
        pos = np.asarray(gt.positives, dtype=np.int64).reshape(-1, 2)
        pos = pos[evaluated[pos[:, 0]] & evaluated[pos[:, 1]] & (gt.split[pos[:, 0]] == gt.split[pos[:, 1]])]
        database = None if gt.database is None else np.asarray(gt.database, bool)
        if gt.query is not None:
            pos = pos[np.asarray(gt.query, bool)[pos[:, 0]]]
        has_pos = np.zeros(len(gt), bool)
        has_pos[pos[:, 0]] = True
        if gt.condition is not None:
            difficulty = difficulties_from_pairs(len(gt), np.asarray(gt.condition).astype(str), pos)
        else:
            difficulty = gt.difficulty
        for s in np.unique(gt.split[ids]):
            in_s = gt.split[ids] == s
            split_ids, split_desc = ids[in_s], desc[in_s]
            q_local = np.nonzero(has_pos[split_ids])[0]
            if not len(q_local):
                continue
            # With a database mask only its samples are ranked; without, every evaluated sample of the split.
            in_db = database[split_ids] if database is not None else np.ones(len(split_ids), bool)
            db_ids, db = split_ids[in_db], split_desc[in_db]
            # The query's own scene (itself included) is removed, so look that much further.
            _, counts = np.unique(gt.scene[db_ids], return_counts=True)
            nn = _search(db, split_desc[q_local], kmax + int(counts.max()))
            q_ids = split_ids[q_local]
            cand = np.where(nn >= 0, db_ids[np.maximum(nn, 0)], -1)
            keep = (nn >= 0) & (gt.scene[np.maximum(cand, 0)] != gt.scene[q_ids][:, None])
            # First kmax kept candidates per query, in rank order.
            order = np.argsort(~keep, axis=1, kind="stable")[:, :kmax]
            ranked = np.take_along_axis(cand, order, axis=1)
            valid = np.take_along_axis(keep, order, axis=1)
            hit = valid & self._is_pos(np.repeat(q_ids[:, None], ranked.shape[1], axis=1), np.maximum(ranked, 0))
            q_all.append(q_ids)
            ranked_all.append(np.where(valid, ranked, -1))
            hits_all.append(hit)
            diff_all.append(difficulty[q_ids])
        if not hits_all:
            raise Bev2prError("no evaluated sample has a positive among the evaluated samples of its split: "
                              "recall is undefined (evaluate a split that has queries)")
        width = max(h.shape[1] for h in hits_all)

        def pad(blocks: list[np.ndarray], value) -> np.ndarray:
            return np.concatenate([np.pad(b, ((0, 0), (0, width - b.shape[1])), constant_values=value) for b in blocks])

        return Rankings(np.concatenate(q_all), pad(ranked_all, -1), pad(hits_all, False), np.concatenate(diff_all))

    def _recall(self, desc: np.ndarray, ids: np.ndarray) -> dict[str, float]:
        r = self._rank(desc, ids, self.k[-1])
        hits, diff, width = r.hits, r.difficulty, r.hits.shape[1]
        found = np.cumsum(hits, axis=1) > 0  # success at rank ≤ j
        col = {k: min(k, width) - 1 for k in self.k}
        out: dict[str, float] = {"queries": float(len(hits))}
        for k in self.k:
            out[f"recall@{k}"] = 100.0 * float(found[:, col[k]].mean())
        gt = self.gt
        if gt.condition is not None or (np.asarray(gt.difficulty).astype(str) != "none").any():
            for sub in DIFFICULTIES:
                m = diff == sub
                out[f"{sub}/queries"] = float(m.sum())
                for k in self.k:
                    out[f"{sub}/recall@{k}"] = 100.0 * float(found[m, col[k]].mean()) if m.any() else float("nan")
            for k in self.k:
                per = [out[f"{sub}/recall@{k}"] for sub in DIFFICULTIES if out[f"{sub}/queries"] > 0]
                out[f"balanced/recall@{k}"] = float(np.mean(per))
        # left_out: the samples outside the database that did not count as queries (no evaluated positive,
        # or not evaluated at all), so that kept + left out = every query candidate of the protocol.
        not_db = None if gt.database is None else ~np.asarray(gt.database, bool)
        if not_db is not None:
            out["left_out"] = float(not_db.sum() - len(hits))
        if gt.group is not None:
            group = np.asarray(gt.group).astype(str)
            q_group = group[r.query]
            for g in self.groups:
                m = q_group == g
                out[f"{g}/queries"] = float(m.sum())
                if not_db is not None:
                    out[f"{g}/left_out"] = float((not_db & (group == g)).sum() - m.sum())
                for k in self.k:
                    out[f"{g}/recall@{k}"] = 100.0 * float(found[m, col[k]].mean()) if m.any() else float("nan")
            for k in self.k:  # the unweighted mean over the groups that have queries (the paper's "Mean")
                per_group = [out[f"{g}/recall@{k}"] for g in self.groups if out[f"{g}/queries"] > 0]
                out[f"mean/recall@{k}"] = float(np.mean(per_group)) if per_group else float("nan")
        return out

    @property
    def groups(self) -> tuple[str, ...]:
        """The ground truth's group names in the order of their first sample (empty without groups)."""
        if self.gt.group is None:
            return ()
        return tuple(dict.fromkeys(np.asarray(self.gt.group).astype(str).tolist()))


def group_table(results: Mapping[str, float | Tensor], groups: Sequence[str], k: Sequence[int] = (1, 5, 10)) -> str:
    """A Markdown table of per-group recall, laid out as the paper's Table 6: one column per group and the mean,
    rows ``R@k`` (percent, one decimal), then ``queries`` and, when reported, ``left out``.

    ``results`` is what :meth:`RecallAtK.compute` returns (keys ``<group>/recall@k``, ``mean/recall@k``,
    ``<group>/queries``, ``<group>/left_out``; no ``test/`` prefix). A group without queries shows ``–``.
    """
    def value(key: str) -> float:
        v = results.get(key, float("nan"))
        return float(v.item() if isinstance(v, Tensor) else v)

    def cell(v: float, digits: int) -> str:
        return "–" if not np.isfinite(v) else f"{v:.{digits}f}"

    cols = [*groups, "mean"]
    lines = ["| recall (%) | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for n in k:
        lines.append(f"| R@{n} | " + " | ".join(cell(value(f"{g}/recall@{n}"), 1) for g in cols) + " |")
    counts = [("queries", "queries")] + ([("left out", "left_out")] if any(f"{g}/left_out" in results
                                                                           for g in groups) else [])
    for label, key in counts:  # counts add up: the mean column holds their sum
        per = [value(f"{g}/{key}") for g in groups]
        lines.append(f"| {label} | " + " | ".join(cell(v, 0) for v in per) + f" | Σ {cell(float(np.nansum(per)), 0)} |")
    return "\n".join(lines)

"""Tables of ``bev2pr report``: the paper's Table 3 (Markdown) and its rows as dicts and CSV, Δ rows included."""
from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from typing import Any

from bev2pr.aggregators.registry import aggregator_title
from bev2pr.app.report.runs import RunResult

#: Column groups of the paper's Table 3, in its order, with their short names.
TABLE_SUBSETS: tuple[tuple[str, str], ...] = (("whole", "Whole"), ("easy", "E"), ("hard", "H"), ("semi_hard", "SH"))
#: The ranks of the table.
TABLE_K: tuple[int, ...] = (1, 5, 10)


def delta_pairs(runs: Sequence[RunResult]) -> list[tuple[str, RunResult, RunResult]]:
    """``(row name, without-BEV run, with-BEV run)`` for each aggregator with exactly one run of each kind."""
    out = []
    for agg in dict.fromkeys(r.aggregator for r in runs):
        without = [r for r in runs if r.aggregator == agg and not r.structural]
        with_ = [r for r in runs if r.aggregator == agg and r.structural]
        if len(without) == 1 and len(with_) == 1:
            out.append((f"Δ {aggregator_title(agg)} (w/ − w/o BEV)", without[0], with_[0]))
    return out


def results_rows(runs: Sequence[RunResult]) -> list[dict[str, Any]]:
    """The table as dicts: ``method``, ``run`` (folder; ``""`` for Δ), ``aggregator``, ``structural``
    (``None`` for Δ), ``<subset>/R@<k>`` for the subsets of :data:`TABLE_SUBSETS` and k in :data:`TABLE_K`
    (percent), and ``<subset>/queries``. One row per run, then a Δ row (with-BEV minus without-BEV) per
    aggregator that has exactly one run of each (:func:`delta_pairs`)."""
    rows: list[dict[str, Any]] = []
    for r in runs:
        row: dict[str, Any] = {"method": r.name, "run": str(r.path), "aggregator": r.aggregator,
                               "structural": r.structural}
        for s, _ in TABLE_SUBSETS:
            for k in TABLE_K:
                row[f"{s}/R@{k}"] = r.recall_at(s, k)
        for s, _ in TABLE_SUBSETS:
            row[f"{s}/queries"] = r.queries(s)
        rows.append(row)
    for name, without, with_ in delta_pairs(runs):
        row = {"method": name, "run": "", "aggregator": without.aggregator, "structural": None}
        for s, _ in TABLE_SUBSETS:
            for k in TABLE_K:
                row[f"{s}/R@{k}"] = with_.recall_at(s, k) - without.recall_at(s, k)
        for s, _ in TABLE_SUBSETS:
            row[f"{s}/queries"] = None
        rows.append(row)
    return rows


def _cell(v: float, delta: bool) -> str:
    if v is None or not math.isfinite(v):
        return "–"
    return f"{v:+.1f}" if delta else f"{v:.1f}"


def results_table(runs: Sequence[RunResult]) -> str:
    """The paper's Table 3 as Markdown: one row per run, R@1/R@5/R@10 (percent, one decimal) for Whole,
    Easy (E), Hard (H) and Semi-Hard (SH), then the Δ rows (signed); ``–`` where a subset has no queries."""
    cols = [f"{short} R@{k}" for _, short in TABLE_SUBSETS for k in TABLE_K]
    lines = ["| Method | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]
    for row in results_rows(runs):
        delta = row["structural"] is None
        cells = [_cell(row[f"{s}/R@{k}"], delta) for s, _ in TABLE_SUBSETS for k in TABLE_K]
        name = str(row["method"]).replace("|", "\\|")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def results_csv(runs: Sequence[RunResult]) -> str:
    """The rows of :func:`results_rows` as CSV: ``method, run, aggregator, structural``, then
    ``whole_R@1`` … ``semi_hard_R@10`` (percent, 4 decimals, ``nan`` without queries) and the query counts."""
    rows = results_rows(runs)
    keys = [f"{s}/R@{k}" for s, _ in TABLE_SUBSETS for k in TABLE_K]
    qkeys = [f"{s}/queries" for s, _ in TABLE_SUBSETS]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["method", "run", "aggregator", "structural", *(k.replace("/", "_") for k in keys + qkeys)])
    for row in rows:
        st = "" if row["structural"] is None else str(row["structural"]).lower()
        w.writerow([row["method"], row["run"], row["aggregator"], st, *(f"{row[k]:.4f}" for k in keys),
                    *("" if row[k] is None else str(row[k]) for k in qkeys)])
    return buf.getvalue()


__all__ = ["TABLE_K", "TABLE_SUBSETS", "delta_pairs", "results_csv", "results_rows", "results_table"]

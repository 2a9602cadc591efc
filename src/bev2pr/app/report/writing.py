"""The report folder of ``bev2pr report``: ``results.md`` and what it shows, written as one atomic output."""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from bev2pr.app.report.figures import plot_bev, plot_recall_curves, plot_retrievals
from bev2pr.app.report.runs import ReportError, RunResult, load_bev_examples
from bev2pr.app.report.tables import TABLE_SUBSETS, results_csv, results_table
from bev2pr.utils.io import atomic_output_dir, write_text_atomic


def default_out(run: str | Path) -> Path:
    """The default report folder: ``report/`` beside the run's ``<name>/`` folder (``runs/report`` for
    ``runs/<name>/version_<n>``)."""
    return Path(run).parent.parent / "report"


def report_markdown(runs: Sequence[RunResult], bev_note: str | None = None) -> str:
    """The text of ``results.md``: the table, query counts, the runs and the pictures."""
    lines = ["# BEV²PR results", "",
             "Recall@k (%) on the test split — the numbers `bev2pr vpr test` logs — in the layout of the paper's "
             "Table 3: Whole, Easy (E), Hard (H), Semi-Hard (SH). Δ: with BEV minus without BEV.", "",
             results_table(runs), "", "Test queries:", ""]
    for r in runs:
        counts = ", ".join(f"{short} {r.queries(s)}" for s, short in TABLE_SUBSETS[1:])
        lines.append(f"- {r.name}: {r.queries()} ({counts}); run `{r.path}`, aggregator `{r.aggregator}`, "
                     f"structural `{str(r.structural).lower()}`")
    lines += ["", "![Recall@N](recall_at_n.png)", "", "![Retrieval examples](retrieval_examples.png)", ""]
    lines += [bev_note if bev_note else "![BEV predictions beside ground truth](bev_examples.png)", ""]
    return "\n".join(lines)


def write_report(runs: Sequence[RunResult], out: str | Path, stage1: str | Path | None = None,
                 overwrite: bool = False, n_queries: int = 4, n_bev: int = 4) -> Path:
    """Write the report folder ``out`` atomically: ``results.md``, ``results.csv``, ``recall_at_n.png``,
    ``retrieval_examples.png`` and, with a Stage I run ``stage1``, ``bev_examples.png`` (without it,
    ``results.md`` says it was skipped). ``out`` must be new or empty, or an earlier report with ``overwrite``.
    Returns ``out``."""
    if not runs:
        raise ReportError("give at least one Stage II run")
    examples = load_bev_examples(stage1, n_bev) if stage1 is not None else None
    note = None if examples is not None else ("BEV predictions: skipped — no Stage I run given "
                                              "(`bev2pr report … --stage1 runs/<stage I name>/version_<n>`).")
    with atomic_output_dir(out, "report", overwrite) as tmp:
        write_text_atomic(tmp / "results.md", report_markdown(runs, note))
        write_text_atomic(tmp / "results.csv", results_csv(runs))
        plot_recall_curves(runs, tmp / "recall_at_n.png")
        plot_retrievals(runs, tmp / "retrieval_examples.png", n_queries=n_queries)
        if examples is not None:
            plot_bev(examples, tmp / "bev_examples.png")
    return Path(out)


__all__ = ["default_out", "report_markdown", "write_report"]

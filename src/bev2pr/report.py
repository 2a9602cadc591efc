"""``bev2pr.report``: the stable import path of the report library, which lives in :mod:`bev2pr.app.report`
(``from bev2pr.report import load_runs, results_table, plot_recall_curves``)."""
from bev2pr.app.report import *  # noqa: F403
from bev2pr.app.report import __all__  # noqa: F401

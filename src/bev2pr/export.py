"""``bev2pr.export``: the stable import path of the export library, which lives in :mod:`bev2pr.app.export`."""
from bev2pr.app.export import *  # noqa: F403
from bev2pr.app.export import __all__  # noqa: F401

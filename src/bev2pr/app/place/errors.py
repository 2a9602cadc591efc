"""The error of ``bev2pr place`` and ``bev2pr query``."""
from __future__ import annotations

from bev2pr.place.errors import PlaceDatabaseError


class PlaceBuildError(PlaceDatabaseError):
    """A checkpoint, source, camera or query image that cannot be used; the message says what would do."""

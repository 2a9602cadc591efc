"""The error of the place database."""
from __future__ import annotations

from bev2pr.errors import Bev2prError


class PlaceDatabaseError(Bev2prError):
    """A database folder, index type or addition that cannot be used; the message says what would do."""

"""The one error type of bev2pr's data layer."""
from __future__ import annotations

from bev2pr.errors import Bev2prError


class DatasetError(Bev2prError):
    """A dataroot, table, image or index that is not what bev2pr needs; the message says what is expected."""

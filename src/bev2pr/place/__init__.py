"""The place database: descriptors, tokens, poses and a faiss index in one folder (:class:`PlaceDatabase`).

Knows no model and no dataset (it imports neither ``bev2pr.vpr`` nor ``bev2pr.data``): building one from a
Stage II checkpoint and a dataroot, and embedding query images, is :mod:`bev2pr.app.place`'s work.
"""
from bev2pr.utils.lazy import lazy_exports

_EXPORTS = {
    "IndexType": "index_type",
    "PlaceDatabase": "database",
    "PlaceDatabaseError": "errors",
    "SearchResult": "search",
    "parse_index_type": "index_type",
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)

__all__ = ["IndexType", "PlaceDatabase", "PlaceDatabaseError", "SearchResult", "parse_index_type"]

"""``bev2pr place build|add|info`` and ``bev2pr query``: a place database from a Stage II model, and its queries.

The app wing's place commands: they read a Stage II checkpoint (``weights_only``), the
VPR-NuScenes index and images through ``bev2pr.data``, run :class:`~bev2pr.vpr.BEV2PRModule`, and hand plain
arrays to :class:`bev2pr.place.PlaceDatabase`, which knows neither.

Where places come from (:class:`PlaceSource`):

* ``index`` — a split of a dataroot's index (``--dataroot D --index-dir I --split test``; both default to the
  checkpoint's own data): each sample's image through the checkpoint's image transform; pose = the index's image
  position ``x, y`` and ``heading_deg``, with its scene, location and timestamp;
* ``predictions`` — the ``descriptors.npy`` + ``tokens.csv`` of ``bev2pr vpr predict`` (rows named by sample
  tokens of that index); the first sample is embedded again and must match, so that the recorded model is the one
  that made them;
* ``images`` — a folder of images with ``poses.csv`` (:mod:`bev2pr.app.poses`): ``image,x,y`` in metres, optional
  ``heading_deg`` (may be empty), ``token`` (default: the image path), ``scene``, ``location``, ``timestamp``. A
  structural (BEV) model needs the cameras: ``--camera camera.json`` (:class:`VehicleCamera`) for the whole
  folder, else the folder's own ``camera.json``, else a ``camera`` column naming one per image.

A query image needs its camera too when the model has the structural stream: an image of the database's
dataroot (a path under it, or a sample token) takes it from the index; an image of an ``images`` source from that
source's camera; any other image from ``--camera-from TOKEN`` (a sample of the database's index shot by the same
rig at the same image size) or ``--camera camera.json``.
"""
from bev2pr.app.describe import default_device, embed, load_model, model_record, transform_of
from bev2pr.app.images import CAMERA_JSON, VehicleCamera, plain_item, read_rgb
from bev2pr.app.place.errors import PlaceBuildError
from bev2pr.app.place.queries import (
    QueryImage,
    QueryResult,
    format_results,
    query_database,
    query_picture,
    resolve_queries,
    results_json,
)
from bev2pr.app.place.sources import (
    PLACE_SPLITS,
    PlaceSource,
    add_source,
    add_to_database,
    build_database,
    check_index_type,
    check_split,
    database_checkpoint,
    read_stage2,
)

__all__ = ["CAMERA_JSON", "PLACE_SPLITS", "PlaceBuildError", "PlaceSource", "QueryImage", "QueryResult",
           "VehicleCamera", "add_source", "add_to_database", "build_database", "check_index_type",
           "check_split", "database_checkpoint", "default_device", "embed", "format_results", "load_model",
           "model_record", "plain_item", "query_database", "query_picture", "read_rgb",
           "read_stage2", "resolve_queries", "results_json", "transform_of"]

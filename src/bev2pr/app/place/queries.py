"""``bev2pr query``: query images resolved with their cameras, searched in a database, printed and drawn
(see :mod:`bev2pr.app.place`)."""
from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bev2pr.app.describe import embed, load_model, transform_of
from bev2pr.app.images import VehicleCamera, plain_item, read_rgb
from bev2pr.app.place.errors import PlaceBuildError
from bev2pr.app.place.sources import database_checkpoint
from bev2pr.data.datasets import FrontCameraImages
from bev2pr.data.errors import DatasetError
from bev2pr.data.index import VPRIndex
from bev2pr.data.transforms import ResizeCrop
from bev2pr.eval.pictures import draw_retrievals, stack_rows
from bev2pr.geometry import rotation_matrices
from bev2pr.place.database import PlaceDatabase
from bev2pr.protocol import same_place
from bev2pr.utils.io import write_image_atomic
from bev2pr.vpr.checkpoint import Stage2Checkpoint


@dataclass
class QueryImage:
    """One query: what was asked, its image and model input, and what is known of it.

    Attributes:
        label: the argument as given. image: ``(H, W, 3)`` uint8 RGB (for the picture). item: the model input.
        token, scene, location: of a sample of the database's index or image folder (else ``None``).
        pose: ``(x, y, heading_deg)`` when known. rule: ``(dist_m, angle_deg)`` of "the same place" (the index's).
    """

    label: str
    image: np.ndarray
    item: dict
    token: str | None = None
    scene: str | None = None
    location: str | None = None
    pose: tuple[float, float, float] | None = None
    rule: tuple[float, float] = (10.0, 30.0)


@dataclass
class QueryResult:
    """A query and its ``matches``: one :meth:`PlaceDatabase.place` dict per rank with ``rank``, ``distance``
    (Euclidean) and ``same_place`` (within the index's ``dist_m`` and ``angle_deg`` of the query's pose, same
    location; ``None`` when the query's pose is unknown)."""

    query: QueryImage
    matches: list[dict] = field(default_factory=list)

    def to_json(self) -> dict:
        """Plain values: ``query``, ``token``, ``scene``, ``location``, ``pose`` and ``matches``."""
        q = self.query
        pose = None if q.pose is None else dict(zip(("x", "y", "heading_deg"), (_num(v) for v in q.pose)))
        matches = [{k: (_num(v) if isinstance(v, float) else v) for k, v in m.items() if k != "source"}
                   for m in self.matches]
        return {"query": q.label, "token": q.token, "scene": q.scene, "location": q.location, "pose": pose,
                "matches": matches}


def _num(v: float) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


class _Sources:
    """The database's sources, their indexes loaded on first use."""
    def __init__(self, db: PlaceDatabase) -> None:
        self.db = db
        self._index: dict[str, VPRIndex] = {}

    def index(self, s: dict) -> VPRIndex | None:

        if s.get("kind") not in ("index", "predictions") or not s.get("index_dir"):
            return None
        if s["index_dir"] not in self._index:
            try:
                self._index[s["index_dir"]] = VPRIndex.load(s["index_dir"])
            except DatasetError as err:
                raise err.within(f"the index of {self.db.folder}'s source") from None
        return self._index[s["index_dir"]]

    def find_token(self, token: str) -> tuple[dict, int] | None:
        for s in self.db.manifest["sources"]:
            index = self.index(s)
            if index is not None:
                hit = np.nonzero(index.tokens == token)[0]
                if len(hit):
                    return s, int(hit[0])
        return None

    def find_path(self, path: Path) -> tuple[dict, int | None] | None:
        """The source holding image ``path``: ``(index source, its row)`` or ``(images source, None)``."""
        real = path.resolve()
        for s in self.db.manifest["sources"]:
            root = s.get("dataroot") if s.get("kind") in ("index", "predictions") else s.get("root")
            if not root:
                continue
            try:
                rel = real.relative_to(Path(root).resolve()).as_posix()
            except ValueError:
                continue
            index = self.index(s)
            if index is None:
                return s, None
            hit = np.nonzero(np.asarray(index["image"]).astype(str) == rel)[0]
            if len(hit):
                return s, int(hit[0])
        return None


def _index_query(label: str, s: dict, index: VPRIndex, row: int, transform: ResizeCrop,
                 structural: bool) -> QueryImage:

    samples = index.samples(s["dataroot"])
    rgb = read_rgb(samples.image_path(row), what=f"image of sample {index.tokens[row]}")
    item = FrontCameraImages(samples, transform).item(row)
    if not structural:
        item = {"image": item["image"]}
    c = index.columns
    return QueryImage(label, rgb, item, str(c["sample_data_token"][row]), str(c["scene_name"][row]),
                      str(c["location"][row]), (float(c["x"][row]), float(c["y"][row]), float(c["heading_deg"][row])),
                      (float(index.config.dist_m), float(index.config.angle_deg)))


def resolve_queries(db: PlaceDatabase, ck: Stage2Checkpoint, queries: Sequence[str], camera_from: str | None = None,
                    camera_json: str | None = None) -> list[QueryImage]:
    """Each query (an image path, or a sample token of the database's index) as a :class:`QueryImage`, with the
    camera the structural stream needs (module doc).

    Raises:
        PlaceBuildError: neither a file nor a known token; a foreign image without a camera for a BEV model.
    """
    sources = _Sources(db)
    transform = transform_of(ck)
    fallback: VehicleCamera | None = None
    if camera_json:
        fallback = VehicleCamera.from_json(camera_json)
    elif camera_from:
        hit = sources.find_token(camera_from)
        if hit is None:
            raise PlaceBuildError(f"--camera-from {camera_from}: no sample of the database's index has that token")
        s, row = hit
        samples = sources.index(s).samples(s["dataroot"])
        fallback = VehicleCamera(int(samples.width[row]), int(samples.height[row]), samples.intrinsics[row],
                          samples.rotation[row], samples.translation[row])
    out = []
    for q in queries:
        path = Path(q)
        if path.is_file():
            hit = sources.find_path(path)
            if hit is not None and hit[1] is not None:
                out.append(_index_query(q, hit[0], sources.index(hit[0]), hit[1], transform, ck.structural))
                continue
            rgb = read_rgb(path, what="query image")
            known = None
            camera = fallback
            if hit is not None:  # an image of an image-folder source: its camera, and its pose if it is a place
                s = hit[0]
                if camera is None and s.get("camera"):
                    cam = s["camera"]

                    camera = VehicleCamera(int(cam["width"]), int(cam["height"]), np.asarray(cam["camera_intrinsic"]),
                                    rotation_matrices(np.asarray([cam["rotation"]]))[0], np.asarray(cam["translation"]))
                rel = path.resolve().relative_to(Path(s["root"]).resolve()).as_posix()
                rows = np.nonzero(db.places["image"] == rel.encode())[0]
                known = db.place(int(rows[0])) if len(rows) else None
            if ck.structural and camera is None:
                roots = [s.get("dataroot") or s.get("root") for s in db.manifest["sources"]]
                raise PlaceBuildError(
                    f"query image {q} is not an image of the database's sources ({', '.join(map(str, roots))}), and "
                    f"the model's structural (BEV) stream needs its camera: give --camera-from TOKEN (a sample of the "
                    f"database's index shot by the same camera at the same image size) or --camera camera.json "
                    f"(intrinsics, mounting and image size; see `bev2pr query --help`)")
            item = camera.item(rgb, transform, f"query image {q}") if ck.structural else plain_item(rgb, transform)
            qi = QueryImage(q, rgb, item)
            if known is not None:
                qi.token, qi.scene, qi.location = known["token"], known["scene"] or None, known["location"] or None
                if known["x"] is not None:
                    heading = known["heading_deg"]
                    qi.pose = (known["x"], known["y"], math.nan if heading is None else heading)
            out.append(qi)
            continue
        hit = sources.find_token(q)
        if hit is None:
            dirs = [str(s["index_dir"]) for s in db.manifest["sources"] if s.get("index_dir")]
            raise PlaceBuildError(f"query {q!r} is neither an image file nor a sample token of the database's index "
                                  f"({', '.join(dirs) or 'it has none'})")
        out.append(_index_query(q, hit[0], sources.index(hit[0]), hit[1], transform, ck.structural))
    return out


def _same_place(q: QueryImage, m: dict) -> bool | None:
    if q.pose is None or m["x"] is None:
        return None
    if q.location and m["location"] and q.location != m["location"]:
        return False  # nuScenes' maps have separate coordinate frames
    heading = None if m["heading_deg"] is None else math.radians(m["heading_deg"])
    return same_place(q.pose[:2], (m["x"], m["y"]), math.radians(q.pose[2]), heading, *q.rule)


def query_database(db: PlaceDatabase, queries: Sequence[str], k: int = 5, ckpt: str | os.PathLike | None = None,
                   camera_from: str | None = None, camera_json: str | None = None, nprobe: int | None = None,
                   ef_search: int | None = None, rerank: int | None = None, exclude_scene: bool = False,
                   device: str | None = None, batch_size: int = 16) -> list[QueryResult]:
    """``bev2pr query``: describe each query with the database's model and return its ``k`` nearest places.

    Args:
        exclude_scene: leave out places of the query's own scene (a query of the database's index): the others
            are the revisits.
    """
    ck = database_checkpoint(db, ckpt)
    kind = db.index_type
    for name, value, ok in (("--nprobe", nprobe, kind.is_ivf), ("--ef-search", ef_search, kind.kind == "hnsw"),
                            ("--rerank", rerank, kind.kind == "ivf_pq")):
        if value is not None and not ok:
            raise PlaceBuildError(f"{name} does not apply to the index of {db.folder}, which is {kind}")
    items = resolve_queries(db, ck, queries, camera_from, camera_json)
    model = load_model(ck, device)
    desc = embed(model, [q.item for q in items], batch_size)
    scenes = db.places["scene"]
    extra = max((int((scenes == q.scene.encode()).sum()) for q in items if q.scene), default=0) if exclude_scene else 0
    found = db.search(desc, min(k + extra, max(len(db), 1)), nprobe=nprobe, ef_search=ef_search, rerank=rerank)
    results = []
    for q, dist, ids in zip(items, found.distances, found.ids):
        matches = []
        for d, i in zip(dist, ids):
            if i < 0 or len(matches) == k:
                continue
            m = db.place(int(i))
            if exclude_scene and q.scene and m["scene"] == q.scene:
                continue
            matches.append({"rank": len(matches) + 1, "distance": float(d), **m})
            matches[-1]["same_place"] = _same_place(q, m)
        results.append(QueryResult(q, matches))
    return results


def format_results(results: Sequence[QueryResult]) -> str:
    """The text table of ``bev2pr query``: per query a line, then one line per match."""
    lines = []
    for r in results:
        q = r.query
        known = [f"sample {q.token}"] if q.token else []
        known += [q.scene] if q.scene else []
        if q.pose is not None:
            known.append(f"x {q.pose[0]:.1f} y {q.pose[1]:.1f} heading {q.pose[2]:.0f}°")
        lines.append(f"query {q.label}" + (f" ({', '.join(known)})" if known else ""))
        lines.append(f"{'rank':>4}  {'distance':>8}  {'x':>9}  {'y':>9}  {'heading':>7}  {'same place':<10}  "
                     f"{'scene':<12}  token")
        for m in r.matches:
            same = {True: "yes", False: "no", None: "?"}[m["same_place"]]
            xy = [f"{v:9.1f}" if v is not None else f"{'-':>9}" for v in (m["x"], m["y"])]
            head = f"{m['heading_deg']:7.0f}" if m["heading_deg"] is not None else f"{'-':>7}"
            lines.append(f"{m['rank']:>4}  {m['distance']:8.4f}  {xy[0]}  {xy[1]}  {head}  {same:<10}  "
                         f"{m['scene'] or '-':<12}  {m['token']}")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def _match_image(m: dict) -> np.ndarray:
    s = m.get("source") or {}
    root = s.get("dataroot") if s.get("kind") in ("index", "predictions") else s.get("root")
    if not root or not m["image"]:
        raise PlaceBuildError(f"place {m['token']} records no image file (its source: {s or 'none'}); no picture")
    return read_rgb(Path(root) / m["image"], what=f"image of place {m['token']} (moved since the database was built?)")


def query_picture(results: Sequence[QueryResult], path: str | os.PathLike | None = None,
                  height: int = 96) -> np.ndarray:
    """Each query beside its matches (:func:`bev2pr.eval.pictures.draw_retrievals`), one row per query, framed
    green where ``same_place``, red where not, grey where unknown. Returns RGB ``(H, W, 3)`` uint8; written as PNG
    to ``path`` when given."""
    rows = []
    for r in results:
        labels = [f"#{m['rank']} d={m['distance']:.2f}" for m in r.matches]
        rows.append(draw_retrievals(r.query.image, [_match_image(m) for m in r.matches],
                                    [m["same_place"] for m in r.matches], labels=labels,
                                    query_label="query" + (f" {r.query.scene}" if r.query.scene else ""),
                                    height=height))
    pic = stack_rows(rows)
    if path is not None:
        write_image_atomic(Path(path), np.ascontiguousarray(pic[..., ::-1]), strict=True)
    return pic


def results_json(db: PlaceDatabase, results: Sequence[QueryResult], k: int) -> dict[str, Any]:
    """The ``--json`` output: ``database``, ``index``, ``k``, ``queries`` (each :meth:`QueryResult.to_json`)."""
    return {"database": str(db.folder), "index": str(db.index_type), "k": int(k),
            "queries": [r.to_json() for r in results]}

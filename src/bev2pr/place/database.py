"""``PlaceDatabase``: place descriptors, their tokens and poses, and a faiss index, in one folder.

A database folder (written as one atomic output, :func:`bev2pr.utils.io.atomic_output_dir`, command ``place``)::

    descriptors.npy   (N, D) float32, row i = place i; read memory-mapped (np.load(mmap_mode="r"))
    places.npy        (N,) structured: token, x, y, heading_deg, scene, location, timestamp, image, source
    index.faiss       the faiss index of the descriptors (ids = rows); none for ``flat``
    manifest.json     format, dim, count, index type and search defaults, model record, sources (written last)
    .bev2pr-output.json

Index types (``index=``, :func:`parse_index_type`):

* ``flat`` — exact L2 search: faiss's brute-force kernel (``faiss.knn``, what ``IndexFlatL2.search`` runs)
  straight over the memory-mapped ``descriptors.npy``, so no second copy of the vectors is kept;
* ``ivf<nlist>,flat`` — ``IndexIVFFlat`` with ``nlist`` lists, ``nprobe`` of them visited per query;
* ``ivf<nlist>,pq<m>`` — ``IndexIVFPQ`` (``m`` sub-quantizers of 8 bits), whose ``rerank`` best candidates are
  re-ranked by their exact distance to the stored descriptors (read from the memory map): the distances
  returned are exact;
* ``hnsw<M>`` — ``IndexHNSWFlat`` with ``M`` links per node, ``efSearch`` candidates per query.

IVF indexes are trained (k-means, and PQ codebooks) on a seeded sample of the descriptors present when the
index is first built (at the first :meth:`~PlaceDatabase.search` or :meth:`~PlaceDatabase.save`); descriptors
added later join the trained index. ``index.faiss`` is written with ``faiss.write_index`` and read back with
``IO_FLAG_MMAP`` (IVF: memory-mapped inverted lists) or ``IO_FLAG_MMAP_IFC`` (HNSW: memory-mapped vectors).

Distances are Euclidean (L2, not squared). The module knows no model and no dataset: callers hand it
descriptors, tokens and poses, and a model record (``{"sha256": …}``) that every later addition must match.
"""
from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Sequence
from pathlib import Path

import faiss
import numpy as np

from bev2pr.place.errors import PlaceDatabaseError
from bev2pr.place.index_type import IndexType, new_faiss_index, parse_index_type
from bev2pr.place.records import (
    FIELD_ORDER,
    STRING_FIELDS,
    as_float32_rows,
    block_rows,
    concat_places,
    encode_strings,
    gather_rows,
    places_dtype,
)
from bev2pr.place.search import SearchResult, exact_rerank, flat_search
from bev2pr.utils.io import OUTPUT_MARKER, atomic_output_dir, check_output_dir, write_text_atomic
from bev2pr.utils.progress import progress_bar
from bev2pr.utils.warn import warn

#: The ``bev2pr`` command named in a database folder's output marker.
COMMAND = "place"
#: Version of the folder layout; another version is refused on load with the command that rebuilds it.
DB_FORMAT = 1
DESCRIPTORS, PLACES, INDEX, MANIFEST = "descriptors.npy", "places.npy", "index.faiss", "manifest.json"
#: String fields of ``places.npy`` (UTF-8 bytes), then the numeric ones.
ADD_CHUNK = 65536  # rows handed to faiss per call: a progress bar step, and bounded temporary memory


class PlaceDatabase:
    """A place database (module doc). Make one with :meth:`create` or :meth:`load`; :meth:`add`, :meth:`search`,
    :meth:`save`.

    Attributes:
        folder: the database folder (written by :meth:`save`).
        manifest: ``format``, ``dim``, ``count``, ``index`` (``type``, ``nlist``, ``m``, ``trained_on``, ``file``),
            ``search`` (defaults: ``nprobe``, ``ef_search``, ``rerank``), ``metric`` (``l2``), ``model`` (a
            record with ``sha256``, or ``None``), ``sources`` (what each place's ``source`` field refers to).
    """

    def __init__(self, folder: Path, manifest: dict, parts: list[np.ndarray], places: list[np.ndarray],
                 index=None, index_rows: int = 0, mmapped: bool = False, overwrite: bool = False) -> None:
        self.folder = Path(folder)
        self.manifest = manifest
        self._parts = parts  # descriptor blocks; the first may be the memory map of descriptors.npy
        self._places = places
        self._index = index
        self._index_rows = index_rows  # rows [0, index_rows) are in self._index
        self._mmapped = mmapped  # self._index was read memory-mapped: read-only, reload before adding
        self._overwrite = overwrite
        self._row_of: dict[bytes, int] | None = None

    # --- making one ---------------------------------------------------------------------------------------------
    @classmethod
    def create(cls, folder: str | os.PathLike, dim: int, index: str = "flat", model: dict | None = None,
               nprobe: int | None = None, ef_search: int | None = None, rerank: int | None = None,
               train_size: int | None = None, seed: int = 0, overwrite: bool = False) -> PlaceDatabase:
        """An empty database that :meth:`save` will write to ``folder`` (nothing is written before).

        Args:
            dim: descriptor length D.
            index: index type (:func:`parse_index_type`; default exact ``flat``).
            model: the model record (``{"sha256": …, …}``) that every :meth:`add` must name; ``None``: none.
            nprobe: default lists visited per query (IVF; default ``max(1, nlist // 64)``).
            ef_search: default HNSW search depth (default 64).
            rerank: default PQ candidates re-ranked exactly (default 400; at least ``k``).
            train_size: descriptors sampled to train an IVF index (default ``max(40·nlist, 10000)``).
            seed: seed of that sample.
            overwrite: let :meth:`save` replace an earlier database in ``folder``.

        Raises:
            PlaceDatabaseError: a bad ``dim``, index type or default. OutputExistsError: ``folder`` may not be
            written (another command's output, a non-empty foreign folder, or a database without ``overwrite``).
        """
        if isinstance(dim, bool) or not isinstance(dim, (int, np.integer)) or dim < 1:
            raise PlaceDatabaseError(f"dim must be a positive integer (the descriptor size), got {dim!r}")
        kind = parse_index_type(index, int(dim))
        check_output_dir(folder, COMMAND, overwrite, flag="database folder")
        defaults = {"nprobe": nprobe if nprobe is not None else (max(1, kind.nlist // 64) if kind.is_ivf else None),
                    "ef_search": ef_search if ef_search is not None else (64 if kind.kind == "hnsw" else None),
                    "rerank": rerank if rerank is not None else (400 if kind.kind == "ivf_pq" else None)}
        given = {"nprobe": (nprobe, kind.is_ivf), "ef_search": (ef_search, kind.kind == "hnsw"),
                 "rerank": (rerank, kind.kind == "ivf_pq")}
        for name, (v, applies) in given.items():
            if v is not None and not applies:
                raise PlaceDatabaseError(f"{name} does not apply to index type {kind} (nprobe: ivf…; ef_search: hnsw…; "
                                         f"rerank: ivf…,pq…)")
        if train_size is None:
            train_size = max(40 * (kind.nlist or 0), 10_000)
        for name, v in {**defaults, "train_size": train_size}.items():
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1):
                raise PlaceDatabaseError(f"{name} must be a positive integer, got {v!r}")
        manifest = {"format": DB_FORMAT, "dim": int(dim), "count": 0, "metric": "l2",
                    "index": {"type": str(kind), "nlist": kind.nlist, "m": kind.m, "nbits": 8 if kind.kind == "ivf_pq"
                              else None, "ef_construction": 40 if kind.kind == "hnsw" else None,
                              "train_size": int(train_size), "seed": int(seed), "trained_on": None,
                              "file": None if kind.kind == "flat" else INDEX},
                    "search": {k: (int(v) if v is not None else None) for k, v in defaults.items()},
                    "model": model, "sources": []}
        return cls(Path(folder), manifest, [], [], overwrite=overwrite)

    @classmethod
    def load(cls, folder: str | os.PathLike, mmap: bool = True) -> PlaceDatabase:
        """Open a database folder; with ``mmap`` (default) descriptors, places and the index are memory-mapped.

        Raises:
            PlaceDatabaseError: not a database folder, another format, or files that disagree (naming them).
        """
        folder = Path(folder)
        rebuild = f"rebuild it with `bev2pr place build … --out {folder} --overwrite`"
        if not folder.is_dir():
            raise PlaceDatabaseError(f"place database {folder} does not exist; build one with `bev2pr place build "
                                     f"--ckpt CKPT --out {folder}`")
        path = folder / MANIFEST
        if not path.is_file():
            what = "an unfinished or foreign folder" if not (folder / OUTPUT_MARKER).is_file() else "not a database"
            raise PlaceDatabaseError(f"{folder} is not a place database (no {MANIFEST}: {what}); {rebuild}")
        try:
            manifest = json.loads(path.read_text())
        except ValueError as err:
            raise PlaceDatabaseError(f"{path} is not valid JSON ({err}); {rebuild}") from None
        if not isinstance(manifest, dict) or manifest.get("format") != DB_FORMAT:
            got = manifest.get("format") if isinstance(manifest, dict) else None
            raise PlaceDatabaseError(f"{path} is of database format {got!r}, this bev2pr reads format {DB_FORMAT}; "
                                     f"{rebuild}")
        for key in ("dim", "count", "index", "search", "sources"):
            if key not in manifest:
                raise PlaceDatabaseError(f"{path} lacks {key!r}; {rebuild}")
        kind = parse_index_type(manifest["index"]["type"], manifest["dim"])
        mode = "r" if mmap else None
        try:
            desc = np.load(folder / DESCRIPTORS, mmap_mode=mode, allow_pickle=False)
            places = np.load(folder / PLACES, mmap_mode=mode, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise PlaceDatabaseError(f"cannot read the arrays of {folder} ({err}); {rebuild}") from None
        n, dim = manifest["count"], manifest["dim"]
        if desc.shape != (n, dim) or desc.dtype != np.float32 or places.shape != (n,) \
                or set(places.dtype.names or ()) != set(FIELD_ORDER):
            raise PlaceDatabaseError(f"{folder} is inconsistent: {MANIFEST} says {n} × {dim}-d, {DESCRIPTORS} holds "
                                     f"{desc.dtype} {desc.shape}, {PLACES} {places.shape}; {rebuild}")
        index = None
        if kind.kind != "flat":
            # IO_FLAG_MMAP_IFC came after faiss 1.7.4 (the floor): there an HNSW index is read into memory.
            flag = (faiss.IO_FLAG_MMAP if kind.is_ivf else getattr(faiss, "IO_FLAG_MMAP_IFC", 0)) if mmap else 0
            index_path = folder / INDEX
            if not index_path.is_file():
                raise PlaceDatabaseError(f"{folder} lacks {INDEX} (its {kind} index); {rebuild}")
            index = faiss.read_index(str(index_path), flag)
            if index.ntotal != n or index.d != dim:
                raise PlaceDatabaseError(f"{index_path} indexes {index.ntotal} × {index.d}-d vectors but {MANIFEST} "
                                         f"says {n} × {dim}-d; {rebuild}")
        return cls(folder, manifest, [desc] if n else [], [places] if n else [], index, n if index is not None else 0,
                   mmapped=bool(mmap and index is not None), overwrite=True)

    # --- what it holds ------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return sum(len(p) for p in self._parts)

    @property
    def dim(self) -> int:
        """Descriptor length D."""
        return int(self.manifest["dim"])

    @property
    def index_type(self) -> IndexType:
        """The parsed index type."""
        kind = self.__dict__.get("_kind")
        if kind is None:  # fixed at create: parsed once, not at every search
            kind = self._kind = parse_index_type(self.manifest["index"]["type"], self.dim)
        return kind

    @property
    def model(self) -> dict | None:
        """The model record every addition must match (``{"sha256": …}``), or ``None``."""
        return self.manifest.get("model")

    @property
    def descriptors(self) -> np.ndarray:
        """``(N, D)`` float32: the memory map itself after :meth:`load` without additions, else a concatenation."""
        if not self._parts:
            return np.zeros((0, self.dim), np.float32)
        return self._parts[0] if len(self._parts) == 1 else np.concatenate(self._parts)

    @property
    def places(self) -> np.ndarray:
        """``(N,)`` structured array (fields :data:`FIELD_ORDER`; strings as UTF-8 bytes)."""
        if not self._places:
            return np.zeros(0, places_dtype({}))
        return self._places[0] if len(self._places) == 1 else concat_places(self._places)

    @property
    def poses(self) -> np.ndarray:
        """``(N, 3)`` float64 ``x, y, heading_deg`` (NaN where unknown)."""
        p = self.places
        return np.stack([p["x"], p["y"], p["heading_deg"]], axis=1).astype(np.float64)

    @property
    def tokens(self) -> list[str]:
        """Every place's token, in row order."""
        return [t.decode() for t in self.places["token"].tolist()]

    def place(self, row: int) -> dict:
        """Place ``row`` as plain values: ``id``, ``token``, ``x``, ``y``, ``heading_deg`` (``None`` if unknown),
        ``scene``, ``location``, ``timestamp`` (``None`` if unknown), ``image``, ``source`` (a ``sources`` record
        of the manifest, or ``None``)."""
        row = int(row)
        if not 0 <= row < len(self):
            raise IndexError(f"place {row} is not in the database (0 … {len(self) - 1})")
        local = row
        for part in self._places:
            if local < len(part):
                break
            local -= len(part)
        rec, out = part[local], {"id": row}
        for f in FIELD_ORDER:
            v = rec[f]
            if f in STRING_FIELDS:
                out[f] = v.decode()
            elif f == "source":
                s = int(v)
                out[f] = self.manifest["sources"][s] if 0 <= s < len(self.manifest["sources"]) else None
            elif f == "timestamp":
                out[f] = int(v) if v >= 0 else None
            else:
                out[f] = float(v) if math.isfinite(float(v)) else None
        return out

    def rows_of(self, tokens: Sequence[str]) -> np.ndarray:
        """``(len(tokens),)`` int64 rows of the given tokens, ``-1`` for a token the database lacks."""
        if self._row_of is None or len(self._row_of) != len(self):
            self._row_of = {t: i for i, t in enumerate(self.places["token"].tolist())}
        return np.array([self._row_of.get(str(t).encode(), -1) for t in tokens], dtype=np.int64)

    # --- adding -------------------------------------------------------------------------------------------------
    def add(self, descriptors: np.ndarray, tokens: Sequence[str], poses: np.ndarray | None = None, *,
            scene: Sequence[str] | None = None, location: Sequence[str] | None = None,
            timestamp: Sequence[int] | None = None, image: Sequence[str] | None = None,
            source: dict | None = None, model_sha256: str | None = None, skip_existing: bool = False,
            progress: bool = False) -> np.ndarray:
        """Add places; they are searchable at once and written by :meth:`save`.

        Args:
            descriptors: ``(N, D)`` (float32; a memory-mapped array is referenced until :meth:`save`, not copied).
            tokens: ``N`` unique strings naming the places (a sample_data token, an image name).
            poses: ``(N, 2)`` ``x, y`` or ``(N, 3)`` ``x, y, heading_deg`` (metres, degrees; ``None``: unknown).
            scene, location, timestamp, image: optional per-place metadata (``image``: a path relative to the
                source's root, for pictures).
            source: where these places come from (a JSON-able record, e.g. ``{"kind": "index", "dataroot": …}``);
                stored once in the manifest's ``sources``.
            model_sha256: the sha256 of the model that computed ``descriptors``: must equal the database's.
            skip_existing: leave out tokens the database holds already (otherwise they are an error).
            progress: a progress bar while they join a built index.

        Returns:
            ``(N,)`` int64: the row of each given token (an existing row for a skipped one).

        Raises:
            PlaceDatabaseError: another descriptor size or model, non-finite values, repeated tokens, a
            metadata array of another length.
        """
        mine = (self.model or {}).get("sha256")
        if model_sha256 != mine:
            raise PlaceDatabaseError(
                f"descriptors of model {str(model_sha256)[:12] if model_sha256 else 'none'} cannot join the database "
                f"{self.folder}, whose descriptors come from model {str(mine)[:12] if mine else 'none'}"
                + (f" ({self.model.get('checkpoint')})" if self.model and self.model.get("checkpoint") else "")
                + ": distances between two models' descriptors mean nothing; build a new database for that model")
        desc = as_float32_rows(descriptors, self.dim, "descriptors")
        n = len(desc)
        tok = encode_strings(list(tokens) if not isinstance(tokens, np.ndarray) else tokens, n, "tokens")
        bad = sum(int((~np.isfinite(desc[a:a + ADD_CHUNK]).all(axis=1)).sum()) for a in range(0, n, ADD_CHUNK))
        if bad:
            raise PlaceDatabaseError(f"{bad} of {n} descriptors hold NaN or infinite values; a place needs a finite "
                                     f"descriptor")
        uniq, counts = np.unique(tok, return_counts=True)
        if (counts > 1).any():
            raise PlaceDatabaseError(f"token {uniq[counts > 1][0].decode()!r} appears {counts.max()} times among the "
                                     f"places to add; tokens name places and must be unique")
        rows = self.rows_of([t.decode() for t in tok.tolist()]) if len(self) else -np.ones(n, np.int64)
        known = rows >= 0
        if known.any() and not skip_existing:
            first = tok[np.argmax(known)].decode()
            raise PlaceDatabaseError(f"{int(known.sum())} of the {n} places to add are in the database already "
                                     f"(first: {first!r}); pass skip_existing=True (--skip-existing) to add only the "
                                     f"new ones")
        new = ~known
        if poses is None:
            poses = np.full((n, 3), np.nan)
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim != 2 or poses.shape[0] != n or poses.shape[1] not in (2, 3):
            raise PlaceDatabaseError(f"poses must be (N, 2) x, y or (N, 3) x, y, heading_deg with N = {n}, got shape "
                                     f"{poses.shape}")
        strings = {"token": tok, "scene": encode_strings(scene, n, "scene"),
                   "location": encode_strings(location, n, "location"), "image": encode_strings(image, n, "image")}
        ts = np.full(n, -1, np.int64) if timestamp is None else np.asarray(timestamp, dtype=np.int64)
        if ts.shape != (n,):
            raise PlaceDatabaseError(f"timestamp must hold one value per descriptor: {n}, got shape {ts.shape}")
        src = -1
        if source is not None:
            sources = self.manifest["sources"]
            src = sources.index(source) if source in sources else len(sources)
            if src == len(sources):
                json.dumps(source)  # a record the manifest can hold
                sources.append(source)
        k = int(new.sum())
        places = np.zeros(k, places_dtype({f: strings[f].dtype.itemsize for f in STRING_FIELDS}))
        for f in STRING_FIELDS:
            places[f] = strings[f][new]
        places["x"], places["y"] = poses[new, 0], poses[new, 1]
        places["heading_deg"] = poses[new, 2] if poses.shape[1] == 3 else np.nan
        places["timestamp"], places["source"] = ts[new], src
        start = len(self)
        if k:
            part = desc if new.all() else np.ascontiguousarray(desc[new])
            if part is descriptors and not isinstance(part, np.memmap):
                part = part.copy()  # the caller's array may change after this call
            self._parts.append(part)
            self._places.append(places)
            self.manifest["count"] = start + k
            self._row_of = None
            if self._index is not None and self._index.is_trained:
                self.build_index(progress=progress)
        rows = rows.copy()
        rows[new] = start + np.arange(k)
        return rows

    # --- the index ----------------------------------------------------------------------------------------------
    def build_index(self, progress: bool = False) -> None:
        """Train the index if it is new (IVF: on a seeded sample) and add the rows it lacks; :meth:`search` and
        :meth:`save` call it. Nothing to do for ``flat``.

        Raises:
            PlaceDatabaseError: too few descriptors to train the index type (naming the minimum).
        """
        kind, n = self.index_type, len(self)
        if kind.kind == "flat" or (self._index is not None and self._index_rows == n):
            return
        if self._index is None:
            self._index = new_faiss_index(self.index_type, self.dim, self.manifest["index"]["ef_construction"])
            self._index_rows = 0
        if self._mmapped:  # a memory-mapped index is read-only: read it into memory to extend it
            self._index = faiss.read_index(str(self.folder / INDEX))
            self._mmapped = False
        meta = self.manifest["index"]
        if not self._index.is_trained:
            need = max(kind.nlist or 1, 256 if kind.kind == "ivf_pq" else 1)
            if n < need:
                raise PlaceDatabaseError(
                    f"index type {kind} needs at least {need} descriptors to train "
                    f"({'nlist lists' if kind.kind == 'ivf_flat' else 'nlist lists and 256 PQ centroids'}), the "
                    f"database holds {n}: use flat, or a smaller nlist (e.g. ivf{max(1, n // 40)},flat)")
            size = min(n, int(meta["train_size"]))
            rng = np.random.default_rng(int(meta["seed"]))
            sample = np.sort(rng.choice(n, size=size, replace=False)) if size < n else np.arange(n)
            advised = 39 * max(kind.nlist or 1, 256 if kind.kind == "ivf_pq" else 1)  # faiss's 39 per centroid
            if kind.is_ivf:  # one warning of ours instead of faiss's, printed once per PQ sub-quantizer
                self._index.cp.min_points_per_centroid = 1
                if kind.kind == "ivf_pq":
                    self._index.pq.cp.min_points_per_centroid = 1
                if size < advised:
                    warn(f"training the {kind} index on {size} descriptors; faiss advises at least {advised} (39 per "
                         f"centroid), so its lists or codebooks may be poor: for a database this small use flat, or "
                         f"ivf<nlist>,flat with nlist ≤ {max(1, size // 39)}", RuntimeWarning)
            self._index.train(gather_rows(self._parts, sample, self.dim))
            meta["trained_on"] = int(size)
        bar = progress_bar(total=n - self._index_rows, desc=f"bev2pr place: indexing ({kind})", unit="desc",
                   disable=not progress, unit_scale=True)
        chunk = 10_000 if kind.kind == "hnsw" else ADD_CHUNK
        while self._index_rows < n:
            stop = min(n, self._index_rows + chunk)
            self._index.add(block_rows(self._parts, self._index_rows, stop, self.dim))
            bar.update(stop - self._index_rows)
            self._index_rows = stop
        bar.close()

    # --- searching ----------------------------------------------------------------------------------------------
    def search(self, queries: np.ndarray, k: int = 5, nprobe: int | None = None, ef_search: int | None = None,
               rerank: int | None = None) -> SearchResult:
        """The ``k`` nearest places of each query, by Euclidean distance.

        Args:
            queries: ``(Q, D)`` descriptors.
            nprobe: IVF lists visited (default: the manifest's ``search.nprobe``; at most ``nlist``).
            ef_search: HNSW search depth (default: the manifest's; at least ``k``).
            rerank: IVF-PQ candidates re-ranked by exact distance (default: the manifest's; at least ``k``).

        Raises:
            PlaceDatabaseError: queries of another size, a ``k`` < 1, or an option the index type does not have.
        """
        q = as_float32_rows(queries, self.dim, "queries")
        kind = self.index_type
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise PlaceDatabaseError(f"k must be a positive integer, got {k!r}")
        for name, value, ok in (("nprobe", nprobe, kind.is_ivf), ("ef_search", ef_search, kind.kind == "hnsw"),
                                ("rerank", rerank, kind.kind == "ivf_pq")):
            if value is None:
                continue
            if not ok:
                applies = {"nprobe": "ivf<nlist>,… indexes", "ef_search": "hnsw<M> indexes",
                           "rerank": "ivf<nlist>,pq<m> indexes"}[name]
                raise PlaceDatabaseError(f"{name} applies to {applies}; this database's index is {kind}")
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise PlaceDatabaseError(f"{name} must be a positive integer, got {value!r}")
        n, k = len(self), int(k)
        dist = np.full((len(q), k), np.inf, np.float32)
        ids = -np.ones((len(q), k), np.int64)
        if n == 0 or len(q) == 0:
            return SearchResult(dist, ids)
        defaults = self.manifest["search"]
        if kind.kind == "flat":
            d2, found = flat_search(self._parts, q, min(k, n))
        else:
            self.build_index()
            if kind.is_ivf:
                probe = min(int(nprobe or defaults["nprobe"]), kind.nlist)
                params = faiss.SearchParametersIVF(nprobe=probe)
            else:
                params = faiss.SearchParametersHNSW(efSearch=max(int(ef_search or defaults["ef_search"]), k))
            if kind.kind == "ivf_pq":
                width = min(max(int(rerank or defaults["rerank"]), k), n)
                _, cand = self._index.search(q, width, params=params)
                d2, found = exact_rerank(self._parts, q, cand, min(k, n))
            else:
                d2, found = self._index.search(q, min(k, n), params=params)
        found = np.asarray(found, np.int64)
        ok = found >= 0
        dist[:, :found.shape[1]] = np.where(ok, np.sqrt(np.maximum(d2, 0)), np.inf)
        ids[:, :found.shape[1]] = found
        return SearchResult(dist, ids)

    # --- writing ------------------------------------------------------------------------------------------------
    def save(self, progress: bool = False) -> Path:
        """Write the database folder as one atomic output (builds the index first); returns the folder.

        The folder is written into a hidden sibling and renamed into place, so an interruption or error leaves the
        previous database (or nothing) and no temporary behind. ``manifest.json`` is the last file written.
        """
        self.build_index(progress=progress)
        n, dim = len(self), self.dim
        with atomic_output_dir(self.folder, COMMAND, self._overwrite, flag="database folder") as tmp:
            out = np.lib.format.open_memmap(tmp / DESCRIPTORS, mode="w+", dtype=np.float32, shape=(n, dim))
            bar = progress_bar(total=n, desc="bev2pr place: writing descriptors", unit="desc", unit_scale=True,
                       disable=not progress)
            for start in range(0, n, ADD_CHUNK):
                stop = min(n, start + ADD_CHUNK)
                out[start:stop] = block_rows(self._parts, start, stop, self.dim)
                bar.update(stop - start)
            bar.close()
            out.flush()
            del out
            np.save(tmp / PLACES, self.places, allow_pickle=False)
            if self._mmapped:  # unchanged since load; a memory-mapped IVF index would be written as a reference
                shutil.copyfile(self.folder / INDEX, tmp / INDEX)  # to its old file, so copy the file itself
            elif self._index is not None:
                faiss.write_index(self._index, str(tmp / INDEX))
            write_text_atomic(tmp / MANIFEST, json.dumps(self.manifest, indent=1) + "\n")
        # Read back what was written: the blocks held until now may belong to the folder just replaced.
        fresh = PlaceDatabase.load(self.folder, mmap=True)
        self.__dict__.update(fresh.__dict__)
        return self.folder

    def summary(self) -> str:
        """A few lines: size, index type and search defaults, model, sources."""
        m, idx = self.manifest, self.manifest["index"]
        search = ", ".join(f"{k} {v}" for k, v in m["search"].items() if v is not None)
        model = m.get("model") or {}
        lines = [f"place database {self.folder}: {len(self)} places, {self.dim}-d descriptors, index {idx['type']}"
                 + (f" (trained on {idx['trained_on']})" if idx.get("trained_on") else "")
                 + (f"; search defaults: {search}" if search else ""),
                 f"model: sha256 {model['sha256'][:12]}… {model.get('checkpoint', '')}" if model.get("sha256")
                 else "model: none recorded"]
        for i, s in enumerate(m["sources"]):
            lines.append(f"source {i}: " + ", ".join(f"{k} {v}" for k, v in s.items()))
        return "\n".join(lines)


__all__ = ["COMMAND", "DB_FORMAT", "PlaceDatabase"]

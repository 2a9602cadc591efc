"""Torch datasets over a VPR index: front-camera images, BEV pre-training samples, VPR tuples."""
from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from bev2pr.data.errors import DatasetError
from bev2pr.data.ground_truth import BEVGroundTruth
from bev2pr.data.index import VPRIndex
from bev2pr.data.reading import FrontCameraSamples
from bev2pr.data.transforms import ImageAugment, ResizeCrop, to_tensor
from bev2pr.geometry import camera_tensors
from bev2pr.protocol import is_night
from bev2pr.utils.io import write_bytes_atomic

NegativeSampler = Callable[[int, np.ndarray, int, np.random.Generator], np.ndarray]


def random_negatives(query: int, candidates: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Default negative sampler: ``count`` distinct candidates uniformly at random (with replacement if few)."""
    return rng.choice(candidates, size=count, replace=len(candidates) < count)


#: Mixed into the seed of a view's draw, so that views never share a stream with the tuple draws.
_VIEW_STREAM = 0x5649455


def view_rng(seed: int, view: int, row: int) -> np.random.Generator:
    """The generator of view ``view`` (≥ 1) of index row ``row``: a view is the same pixels in every epoch, every
    worker and every run with this ``seed``, so a feature cache can hold it (:class:`ImageViews`)."""
    return np.random.default_rng([int(seed), _VIEW_STREAM, int(view), int(row)])


#: Bumped whenever the cached image would differ (resize interpolation, encoding): old entries are not reused.
#: Version 1 cached JPEGs (quality 95), which changed pixels; version 2 caches lossless PNGs.
IMAGE_CACHE_VERSION = 2
#: zlib level of the cached PNGs: 1 writes fastest, and every level decodes to the same pixels.
CACHE_PNG_COMPRESSION = 1
_PNG_END = b"IEND\xaeB`\x82"  # the last chunk of every complete PNG file


class FrontCameraImages:
    """Loads, resizes and crops CAM_FRONT images, optionally through an on-disk cache of the result.

    The cache holds the transformed uint8 image as a lossless PNG at
    ``cache_dir/<tables hash>/images_<W>x<H>_<crop>_v<version>/<token>-<source>.png``, written
    atomically, where ``<source>`` hashes the source file's size and modification time: a cached image
    is reused only for the same tables, transform, cache version and source file. With it an epoch
    decodes 704×256 PNGs instead of 1600×900 JPEGs. A cached image is exactly the pixels the transform
    gives, so a run with the cache sees what one without it (and ``bev2pr.load(...).describe``) sees.
    Folders of earlier cache versions (``…_v1``, JPEG) are never read; delete them to free their space.
    """

    def __init__(self, samples: FrontCameraSamples, transform: ResizeCrop = ResizeCrop(),
                 cache_dir: str | os.PathLike | None = None) -> None:
        self.samples = samples
        self.transform = transform
        tag = f"images_{transform.size[0]}x{transform.size[1]}_{transform.crop_bottom}_v{IMAGE_CACHE_VERSION}"
        self.cache_dir = samples.cache_root(cache_dir) / tag if cache_dir is not None else None

    def cache_path(self, i: int) -> Path | None:
        """Where sample ``i``'s transformed image is cached (``None`` without a cache or a source file)."""
        if self.cache_dir is None:
            return None
        try:
            st = self.samples.image_path(i).stat()
        except OSError:
            return None
        source = hashlib.sha1(f"{st.st_size}:{st.st_mtime_ns}".encode()).hexdigest()[:10]
        return self.cache_dir / f"{self.samples.token[i]}-{source}.png"

    def load(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(H, W, 3)`` uint8 RGB transformed image of sample ``i``, ``post_rot``, ``post_tran``."""
        s = self.samples
        post_rot, post_tran = self.transform.matrices(int(s.width[i]), int(s.height[i]))
        path = self.cache_path(i)
        if path is not None and path.is_file():
            img = _read_whole_png(path)
            if img is not None and img.shape[:2] == self.transform.size[::-1]:
                return img[..., ::-1], post_rot, post_tran
        src = s.image_path(i)
        img = cv2.imread(str(src), cv2.IMREAD_COLOR)
        if img is None:
            raise DatasetError(f"cannot read image {src} (sample_data {s.token[i]}): missing or not an image file")
        if img.shape[1] != s.width[i] or img.shape[0] != s.height[i]:
            raise DatasetError(f"{src} is {img.shape[1]}x{img.shape[0]} but sample_data says "
                               f"{s.width[i]}x{s.height[i]}")
        out, post_rot, post_tran = self.transform(img[..., ::-1])
        if path is not None:
            ok, buf = cv2.imencode(".png", np.ascontiguousarray(out[..., ::-1]),
                                   [cv2.IMWRITE_PNG_COMPRESSION, CACHE_PNG_COMPRESSION])
            if ok:
                write_bytes_atomic(path, buf.tobytes())
        return out, post_rot, post_tran

    def tensor(self, i: int) -> torch.Tensor:
        """``(3, H, W)`` uint8 RGB transformed image of sample ``i``."""
        return to_tensor(self.load(i)[0])

    def item(self, i: int, image: bool = True, augment: ImageAugment | None = None,
             rng: np.random.Generator | None = None) -> dict[str, torch.Tensor]:
        """Sample ``i`` for a model: ``image`` (3, H, W) uint8 (unless ``image=False``), ``intrinsics`` (3, 3)
        of the original image, ``post_rot`` (3, 3) and ``post_tran`` (3,) of its resize + crop (then of
        ``augment``, drawn from ``rng``, when given), ``bev_from_camera`` (4, 4) camera frame → BEV frame."""
        s = self.samples
        if image:
            img, post_rot, post_tran = self.load(i)
            if augment is not None:
                img, post_rot, post_tran = augment(img, post_rot, post_tran, rng)
        else:
            post_rot, post_tran = self.transform.matrices(int(s.width[i]), int(s.height[i]))
            if augment is not None:
                post_rot, post_tran = augment.cameras(self.transform.size, post_rot, post_tran, rng)
        out = {"image": to_tensor(img)} if image else {}
        return out | camera_tensors(s.intrinsics[i], s.rotation[i], s.translation[i], post_rot, post_tran)


class ImageViews:
    """Augmented views of the training images of Stage II: view 0 of a sample is its image, views 1 … ``views``
    are :class:`~bev2pr.data.transforms.ImageAugment` draws of it fixed by ``(seed, view, row)``
    (:func:`view_rng`).

    A training tuple shows each of its images as view 0 or, with probability ``p``, as one of the augmented views
    (uniformly). Fixed views, rather than a new draw every epoch, let a model that trains from cached frozen
    features (``BEV2PRModule(feature_cache_dir=…)``) compute each view once: it sees exactly the pixels that a
    model reading the images sees.

    Args:
        augment: the augmentation (photometric for the light, geometric changes the cameras too).
        views: augmented views per sample (≥ 1).
        p: chance that a tuple's image is an augmented view.
        seed: seed of the views' draws.
    """

    def __init__(self, augment: ImageAugment, views: int = 4, p: float = 0.5, seed: int = 0) -> None:
        if isinstance(views, bool) or not isinstance(views, (int, np.integer)) or views < 1:
            raise DatasetError(f"augment_views must be an integer ≥ 1 (augmented views of each training image), "
                               f"got {views!r}")
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not 0 <= p <= 1:
            raise DatasetError(f"augment_p must lie in [0, 1] (the chance that a tuple's image is augmented), "
                               f"got {p!r}")
        self.augment, self.views, self.p, self.seed = augment, int(views), float(p), int(seed)

    def draw(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``(n,)`` views of a tuple's ``n`` images: 0 (the image) or 1 … ``views``."""
        return np.where(rng.random(n) < self.p, rng.integers(1, self.views + 1, n), 0).astype(np.int64)

    def item(self, images: FrontCameraImages, row: int, view: int, image: bool = True) -> dict[str, torch.Tensor]:
        """:meth:`FrontCameraImages.item` of ``row`` as view ``view``."""
        if view == 0:
            return images.item(row, image=image)
        return images.item(row, image=image, augment=self.augment, rng=view_rng(self.seed, view, row))

    def key(self) -> dict:
        """What the views' pixels depend on beyond the image: to key caches of model outputs of them."""
        return {"augment": repr(self.augment), "seed": self.seed, "stream": _VIEW_STREAM}


def _read_whole_png(path: Path) -> np.ndarray | None:
    """A cached PNG as BGR, or None when it is unreadable or cut short (no IEND chunk)."""
    try:
        data = path.read_bytes()
    except OSError:
        return None
    if not data.endswith(_PNG_END):
        return None  # a file cut short: rebuild it rather than trust a partial decode
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


class BEVPretrainDataset(Dataset):
    """Stage I samples: image, camera, image transform, camera → BEV transform, ground truth.

    ``images.samples`` row ``i`` is index row ``i``. Item: ``image`` (3, H, W) uint8; ``intrinsics``
    (3, 3) of the original image; ``post_rot`` (3, 3), ``post_tran`` (3,) its resize + crop (and
    augmentation); ``bev_from_camera`` (4, 4) camera frame → BEV frame; ``gt`` (3, H_bev, W_bev) uint8
    in {0, 1}, all three classes; ``id`` the index row; ``token`` the sample_data token. With ``augment``
    the image is augmented with draws fixed by ``(seed, epoch, k)``: key items ``(k, epoch)`` as
    :class:`EpochSampler` hands them out (a plain ``k`` is epoch 0).
    """

    def __init__(self, rows: np.ndarray, images: FrontCameraImages, gt: BEVGroundTruth,
                 augment: ImageAugment | None = None, seed: int = 0) -> None:
        self.rows, self.images, self.gt = np.asarray(rows), images, gt
        self.augment, self.seed = augment, seed

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, key: int | tuple[int, int]) -> dict:
        k, epoch = key if isinstance(key, tuple) else (key, 0)
        i = int(self.rows[k])
        s = self.images.samples
        gt = self.gt(s.token[i], s.location[i], s.rotation[i], s.translation[i])
        rng = np.random.default_rng([self.seed, int(epoch), int(k)]) if self.augment is not None else None
        return {**self.images.item(i, augment=self.augment, rng=rng), "gt": torch.from_numpy(gt),
                "id": torch.tensor(i), "token": str(s.token[i])}


class EpochSampler(Sampler):
    """Shuffles the items anew each epoch and hands each one out as ``(item, epoch)``.

    The epoch comes from ``set_epoch`` (Lightning calls it) or, when given, from ``epoch_fn`` read at
    the start of each pass (e.g. ``lambda: trainer.current_epoch``, which also holds under DDP, where
    Lightning wraps this sampler). Dataset copies in worker processes then need no shared state.
    """

    def __init__(self, n: int, seed: int = 0, shuffle: bool = True, epoch_fn: Callable[[], int] | None = None) -> None:
        self.n, self.seed, self.shuffle, self.epoch_fn = n, seed, shuffle, epoch_fn
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """The epoch of the next pass when there is no ``epoch_fn`` (Lightning calls it before each epoch)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.n

    def __iter__(self) -> Iterator[tuple[int, int]]:
        epoch = int(self.epoch_fn()) if self.epoch_fn is not None else self.epoch
        order = np.random.default_rng([self.seed, epoch]).permutation(self.n) if self.shuffle else np.arange(self.n)
        return iter([(int(k), epoch) for k in order])


class VPRTupleDataset(Dataset):
    """Training tuples of the paper: a query, ``n_positives`` positives, ``n_negatives`` negatives.

    Negatives are drawn from samples of the query's split that are neither its positives nor frames of
    its scene (the paper's rule); ``negative_min_dist_m > 0`` also keeps out samples whose image
    position is that close to the query's (MSLS-style, against near-duplicate "negatives"). Item:
    ``images`` (1 + P + N, 3, H, W) uint8 in the order query, positives, negatives (left out with
    ``load_images=False``, e.g. when a model reads cached features); ``ids`` (1 + P + N,) index rows;
    the cameras ``intrinsics``, ``post_rot``, ``post_tran``, ``bev_from_camera`` (1 + P + N, …) as in
    :meth:`FrontCameraImages.item`. ``images.samples`` row ``i`` is index row ``i``. ``rows`` are the
    samples tuples are drawn from (default: the ``train`` split; ``split_name`` names them in errors);
    positives leaving them are dropped.
    ``hard_positive_fraction`` is the chance that a tuple's positives come from the query's *hard* pairs
    (other light, paper Table 1: night against day) when it has any, instead of from all its positives
    (0: the paper's uniform draw); the hard set asks for exactly those matches.
    With ``views`` (:class:`ImageViews`) each image of a tuple is shown as the image or one of its augmented
    views, and the item holds ``views`` (1 + P + N,) too; the rows drawn are the same as without.
    Draws depend on ``(seed, epoch, item)`` only; index with ``(item, epoch)`` (see :class:`EpochSampler`)
    or with ``item`` and :meth:`set_epoch`.

    Hard-negative mining: :meth:`set_negative_sampler` installs ``fn(query_row, candidate_rows, count,
    rng) -> rows``, e.g. one that picks the candidates nearest to the query's current descriptor.
    Install it before a loader starts its workers (the DataModule's training loader starts new workers
    every epoch, so a sampler set between epochs takes effect in the next one).
    """

    def __init__(self, index: VPRIndex, images: FrontCameraImages, rows: np.ndarray | None = None,
                 n_positives: int = 1, n_negatives: int = 6, seed: int = 0, negative_min_dist_m: float = 0.0,
                 load_images: bool = True, split_name: str | None = None,
                 hard_positive_fraction: float = 0.0, views: ImageViews | None = None) -> None:
        if n_positives < 1 or n_negatives < 1:
            raise DatasetError(f"need n_positives ≥ 1 and n_negatives ≥ 1, got {n_positives}, {n_negatives}")
        if not 0 <= hard_positive_fraction <= 1:
            raise DatasetError(f"hard_positive_fraction must lie in [0, 1], got {hard_positive_fraction!r}")
        self.hard_positive_fraction = float(hard_positive_fraction)
        self.views = views
        self.night = is_night(index["condition"])
        self.index, self.images, self.load_images = index, images, load_images
        self.n_positives, self.n_negatives, self.seed = n_positives, n_negatives, seed
        self.negative_min_dist_m = float(negative_min_dist_m)
        self.xy = np.stack([index["x"], index["y"]], axis=1)
        self.epoch = 0
        self.negative_sampler: NegativeSampler = random_negatives
        split_rows = index.rows("train") if rows is None else np.sort(np.asarray(rows, dtype=np.int64))
        split = split_name or ("train" if rows is None else "given")
        self.split_rows = split_rows
        self.scene_ids = index.scene_ids()
        pos = index.positives
        pos = pos[np.isin(pos[:, 0], split_rows) & np.isin(pos[:, 1], split_rows)]
        order = np.argsort(pos[:, 0], kind="stable")
        pos = pos[order]
        self.queries, starts = np.unique(pos[:, 0], return_index=True)
        self._pos = np.split(pos[:, 1], starts[1:]) if len(pos) else []
        if not len(self.queries):
            raise DatasetError(f"the {split} split has no queries (no sample with a positive in its split)")
        if self.negative_min_dist_m > 0:
            span = float(np.linalg.norm(np.ptp(self.xy[split_rows], axis=0)))
            if self.negative_min_dist_m > span:
                raise DatasetError(f"negative_min_dist_m = {self.negative_min_dist_m:g} m exceeds the {span:.0f} m "
                                   f"that the {split} split spans: no sample could be a negative")

    def set_epoch(self, epoch: int) -> None:
        """The epoch of items indexed by ``item`` alone (an ``(item, epoch)`` index brings its own)."""
        self.epoch = int(epoch)

    def set_negative_sampler(self, fn: NegativeSampler) -> None:
        """Draw negatives with ``fn(query_row, candidate_rows, count, rng) -> rows`` from now on (class doc)."""
        self.negative_sampler = fn

    def __len__(self) -> int:
        return len(self.queries)

    def candidates(self, k: int) -> np.ndarray:
        """Negative candidates of query ``k``: same split, not a positive, not its scene."""
        q = self.queries[k]
        c = self.split_rows[self.scene_ids[self.split_rows] != self.scene_ids[q]]
        c = c[~np.isin(c, self._pos[k])]
        if self.negative_min_dist_m > 0:
            c = c[np.linalg.norm(self.xy[c] - self.xy[q], axis=1) >= self.negative_min_dist_m]
        return c

    def draw(self, k: int, epoch: int | None = None) -> np.ndarray:
        """Rows of the tuple of query ``k``: query, positives, negatives."""
        return self._draw(k, epoch)[0]

    def draw_views(self, k: int, epoch: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Rows of the tuple of query ``k`` and the view each is shown as (0: the image; all 0 without
        ``views``): the draw of :meth:`__getitem__`."""
        rows, rng = self._draw(k, epoch)
        return rows, (self.views.draw(len(rows), rng) if self.views is not None else np.zeros(len(rows), np.int64))

    def _draw(self, k: int, epoch: int | None) -> tuple[np.ndarray, np.random.Generator]:
        rng = np.random.default_rng([self.seed, self.epoch if epoch is None else int(epoch), int(k)])
        pos = self._pos[k]
        if self.hard_positive_fraction > 0:  # an extra draw only then: the paper's tuples stay as they were
            hard = pos[self.night[pos] != self.night[self.queries[k]]]
            if len(hard) and rng.random() < self.hard_positive_fraction:
                pos = hard
        p = rng.choice(pos, size=self.n_positives, replace=len(pos) < self.n_positives)
        cand = self.candidates(k)
        if not len(cand):
            raise DatasetError(f"query {self.index.tokens[self.queries[k]]} has no negative candidate: no sample of "
                               f"its split is neither a positive nor of its scene"
                               + (f" and at least negative_min_dist_m = {self.negative_min_dist_m:g} m away"
                                  if self.negative_min_dist_m > 0 else ""))
        n = np.asarray(self.negative_sampler(int(self.queries[k]), cand, self.n_negatives, rng))
        return np.concatenate([[self.queries[k]], p, n]).astype(np.int64), rng

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, torch.Tensor]:
        k, epoch = key if isinstance(key, tuple) else (key, None)
        rows, views = self.draw_views(k, epoch)
        if self.views is None:
            items = [self.images.item(int(r), image=self.load_images) for r in rows]
        else:
            items = [self.views.item(self.images, int(r), int(v), image=self.load_images) for r, v in zip(rows, views)]
        out = {key: torch.stack([it[key] for it in items]) for key in items[0]}
        if "image" in out:
            out["images"] = out.pop("image")
        out["ids"] = torch.from_numpy(rows)
        if self.views is not None:
            out["views"] = torch.from_numpy(views)
        return out


class EvalImages(Dataset):
    """Images of some index rows for retrieval: :meth:`FrontCameraImages.item` (``image`` left out with
    ``load_images=False``), ``id`` (the index row) and ``token`` (the sample_data token); with ``views`` and
    ``view`` ≥ 1, that augmented view of each (:class:`ImageViews`, e.g. to cache a model's features of it)."""

    def __init__(self, rows: np.ndarray, images: FrontCameraImages, load_images: bool = True,
                 views: ImageViews | None = None, view: int = 0) -> None:
        if view and views is None:
            raise DatasetError(f"view {view} of the images needs their views (augment)")
        self.rows, self.images, self.load_images = np.asarray(rows), images, load_images
        self.views, self.view = views, int(view)

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, k: int) -> dict:
        row = int(self.rows[k])
        item = (self.views.item(self.images, row, self.view, image=self.load_images) if self.view
                else self.images.item(row, image=self.load_images))
        return {**item, "id": torch.tensor(row), "token": str(self.images.samples.token[row])}


"""A cache of the frozen parts' outputs: Stage II then computes only its trainable parts.

The shared bottom and the frozen Stage I model are the bulk of Stage II's compute and never change during
training, so their outputs for every sample (``block11`` and ``bev``, see
:meth:`bev2pr.vpr.BEV2PRNet.frozen`) are computed once and kept on disk as float16 (or float32) ``.npy`` arrays,
read memory-mapped. The folder is named by a sha256 of everything the features depend on — the frozen
weights themselves, the index's tables and settings, the image transform, the image files' sizes and
modification times, and :data:`CACHE_VERSION` — and written into a partial folder that is renamed into
place when complete, so an interrupted build leaves nothing a later run would read.

With augmented training images (``VPRDataModule(augment=…)``) each augmented view of the training rows has a
folder of its own beside the images' (:func:`view_folder`, keyed by the augmentation too), and
:class:`ViewedFeatureCache` looks every row up in the view a batch asks for.
"""
from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from bev2pr.utils.io import atomic_output_dir, write_text_atomic
from bev2pr.utils.progress import progress_bar

CACHE_VERSION = 1


def state_dict_sha256(state_dict: dict) -> str:
    """sha256 of a state dict's names, shapes, dtypes and values, in name order: the same weights give the same
    hash whatever file (``last.ckpt``, ``epoch…ckpt``) holds them, and whatever else the file holds."""
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name]
        h.update(f"{name}:{tuple(t.shape)}:{t.dtype};".encode())
        h.update(t.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def tensors_sha256(module: nn.Module) -> str:
    """sha256 of a module's weights and persistent buffers (:func:`state_dict_sha256` of its state dict)."""
    return state_dict_sha256(module.state_dict())


def cache_key(parts: dict) -> str:
    """16 hex digits of the sha256 of ``parts`` as sorted-key JSON (other values by ``str``): a cache folder's name."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


class FrozenFeatureCache:
    """The frozen features of ``n_rows`` index rows in ``folder`` (``<name>.npy`` each ``(n_rows, …)``).

    Build with :meth:`build`; read with :meth:`lookup`.
    """

    def __init__(self, folder: str | os.PathLike) -> None:
        self.folder = Path(folder)
        meta = json.loads((self.folder / "meta.json").read_text())
        self.names = tuple(meta["names"])
        self.arrays = {n: np.load(self.folder / f"{n}.npy", mmap_mode="r") for n in self.names}
        self.filled = np.load(self.folder / "filled.npy")

    @staticmethod
    def exists(folder: str | os.PathLike) -> bool:
        """Whether ``folder`` holds a built cache (its ``meta.json``)."""
        return (Path(folder) / "meta.json").is_file()

    @classmethod
    @torch.no_grad()
    def build(cls, folder: str | os.PathLike, compute, batches: Iterable[dict], n_rows: int,
              dtype: str = "float16", total: int | None = None, progress: bool = True) -> FrozenFeatureCache:
        """Run ``compute(batch) -> {name: (B, …) tensor}`` over ``batches`` (each with ``id``) and store it.

        The arrays are filled in a hidden partial folder beside ``folder`` and renamed into place at the end
        (:func:`bev2pr.utils.io.atomic_output_dir`: an interruption leaves nothing behind).
        """
        folder = Path(folder)
        with atomic_output_dir(folder, "vpr feature cache", overwrite=True, flag="cache folder") as tmp:
            arrays: dict[str, np.ndarray] = {}
            filled = np.zeros(n_rows, bool)
            for batch in progress_bar(batches, total=total, desc="bev2pr: caching frozen features", unit="batch",
                              disable=not progress):
                out = compute(batch)
                ids = batch["id"].cpu().numpy()
                for name, t in out.items():
                    if name not in arrays:
                        arrays[name] = np.lib.format.open_memmap(tmp / f"{name}.npy", mode="w+", dtype=dtype,
                                                                 shape=(n_rows, *t.shape[1:]))
                    arrays[name][ids] = t.float().cpu().numpy().astype(dtype)
                filled[ids] = True
            for a in arrays.values():
                a.flush()
            del arrays
            np.save(tmp / "filled.npy", filled)
            write_text_atomic(tmp / "meta.json", json.dumps({"names": sorted(n.stem for n in tmp.glob("*.npy")
                                                                             if n.stem != "filled"),
                                                             "rows": int(filled.sum()), "version": CACHE_VERSION})
                              + "\n")
        return cls(folder)

    def lookup(self, ids: Tensor, device=None, dtype=torch.float32, names=None) -> dict[str, Tensor]:
        """The cached features of the index rows ``ids`` (any shape ``S``) as tensors ``(*S, …)``: those named
        in ``names`` (default: all)."""
        flat = ids.reshape(-1).cpu().numpy()
        if not self.filled[flat].all():
            missing = flat[~self.filled[flat]]
            raise KeyError(f"the feature cache {self.folder} lacks index rows {missing[:5].tolist()}: it was built "
                           f"for other samples; delete it to rebuild")
        return {n: torch.from_numpy(np.ascontiguousarray(a[flat])).to(device=device, dtype=dtype)
                .reshape(*ids.shape, *a.shape[1:]) for n, a in self.arrays.items() if names is None or n in names}


class ViewedFeatureCache:
    """The frozen features of the images (:attr:`base`) and of their augmented views 1 … V (:attr:`views`,
    training rows only): :meth:`lookup` reads each row in the view asked for."""

    def __init__(self, base: FrozenFeatureCache, views: Sequence[FrozenFeatureCache] = ()) -> None:
        self.base, self.views = base, list(views)
        self.folder = base.folder

    def lookup(self, ids: Tensor, device=None, dtype=torch.float32, names=None,
               views: Tensor | None = None) -> dict[str, Tensor]:
        """:meth:`FrozenFeatureCache.lookup` of ``ids``, each row in its view of ``views`` (same shape; 0: the
        image, the default)."""
        out = self.base.lookup(ids, device, dtype, names)
        if views is None or not bool((views > 0).any()):
            return out
        views = views.reshape(ids.shape).cpu()
        if int(views.max()) > len(self.views):
            raise KeyError(f"the feature cache {self.folder} holds {len(self.views)} augmented views, a batch asks "
                           f"for view {int(views.max())}")
        for v in views.unique().tolist():
            if v == 0:
                continue
            mask = views == v
            for name, t in self.views[v - 1].lookup(ids.cpu()[mask], device, dtype, names).items():
                out[name][mask.to(out[name].device)] = t
        return out


def view_folder(folder: Path, view: int, parts: dict) -> Path:
    """The folder of augmented view ``view`` beside the images' cache ``folder`` (``frozen-<key>``), keyed by
    ``parts``: what the images' key holds, the augmentation and the rows it holds."""
    return folder.with_name(f"view{view}-{cache_key(parts)}")


def build_viewed_cache(folder: Path, compute: Callable[[dict], dict[str, Tensor]], loader: Callable[[int], Sequence],
                       n_rows: int, views: Sequence[Path] = (), dtype: str = "float16", progress: bool = True) -> None:
    """Build what is missing of the images' cache ``folder`` (view 0: ``loader(0)``'s batches) and of the view
    caches ``views`` (view ``v``: ``loader(v)``), each atomically (:meth:`FrozenFeatureCache.build`)."""
    for v, path in enumerate([folder, *views]):
        if not FrozenFeatureCache.exists(path):
            batches = loader(v)
            FrozenFeatureCache.build(path, compute, batches, n_rows, dtype=dtype, total=len(batches),
                                     progress=progress)

"""What ``predict`` writes into a run's ``predictions/``, with the one writer and the one reader of each file.

* ``tokens.csv``: the header ``token``, then one nuScenes ``sample_data`` token a line, in prediction order.
* Stage II (``bev2pr vpr predict``): ``descriptors.npy``, ``(N, D)`` float32 place descriptors, row ``i`` that of
  line ``i`` of ``tokens.csv``.
* Stage I (``bev2pr bev predict``): ``<token>.png`` per sample, the BEV map on the model's grid (BEV frame: row 0
  far, column 0 left), one 8-bit probability per class in the colour channels, R, G, B = lane_divider,
  ped_crossing, lane_boundary (classes the model lacks are 0).

Every file is written atomically (a temporary sibling renamed into place). Knows no model and no dataset.
"""
from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from bev2pr.errors import Bev2prError
from bev2pr.geometry import CLASSES
from bev2pr.utils.io import write_bytes_atomic, write_image_atomic, write_text_atomic

TOKENS_FILE = "tokens.csv"
DESCRIPTORS_FILE = "descriptors.npy"


class PredictionsError(Bev2prError):
    """A predictions folder or file that is missing or not what ``predict`` writes."""


def _hint(fix: str) -> str:
    return f"; {fix}" if fix else ""


# --- tokens.csv -----------------------------------------------------------------------------------------------

def write_tokens(folder: str | Path, tokens: Sequence[str]) -> Path:
    """Write ``folder/tokens.csv`` (module doc); returns its path."""
    path = Path(folder) / TOKENS_FILE
    write_text_atomic(path, "token\n" + "".join(f"{t}\n" for t in tokens))
    return path


def read_tokens(folder: str | Path, fix: str = "") -> list[str]:
    """The tokens of ``folder/tokens.csv``, in order.

    Args:
        folder: the predictions folder.
        fix: what would mend a bad file, appended to the message (e.g. the command that writes it).

    Raises:
        PredictionsError: a missing or unreadable file, no ``token`` header, a line that is not one token.
    """
    path = Path(folder) / TOKENS_FILE
    if not path.is_file():
        raise PredictionsError(f"{path} is missing{_hint(fix)}")
    try:
        with open(path, newline="") as f:
            lines = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as err:
        raise PredictionsError(f"cannot read {path} ({getattr(err, 'strerror', None) or err}){_hint(fix)}") from None
    if not lines or lines[0] != ["token"]:
        raise PredictionsError(f"{path}: line 1 must be the header 'token' (one sample_data token a line)"
                               f"{_hint(fix)}")
    tokens = []
    for line, rec in enumerate(lines[1:], start=2):
        if not rec:
            continue  # a blank line
        if len(rec) != 1 or not rec[0]:
            raise PredictionsError(f"{path}: line {line} must hold one sample_data token, got {','.join(rec)!r}"
                                   f"{_hint(fix)}")
        tokens.append(rec[0])
    return tokens


# --- Stage II descriptors -------------------------------------------------------------------------------------

def write_descriptors(folder: str | Path, descriptors: np.ndarray, tokens: Sequence[str]) -> Path:
    """Write ``descriptors.npy`` (``(N, D)``, stored float32) and ``tokens.csv`` into ``folder``; returns it."""
    desc = np.asarray(descriptors, dtype=np.float32)
    if desc.ndim != 2 or len(desc) != len(tokens):
        raise PredictionsError(f"descriptors must be (N, D) with one token each, got {desc.shape} and "
                               f"{len(tokens)} tokens")
    buf = io.BytesIO()
    np.save(buf, desc)
    write_bytes_atomic(Path(folder) / DESCRIPTORS_FILE, buf.getvalue(), strict=True)
    write_tokens(folder, tokens)
    return Path(folder)


def read_descriptors(folder: str | Path, fix: str = "", mmap: bool = False) -> tuple[np.ndarray, list[str]]:
    """``(descriptors (N, D) floating-point, tokens)`` of a Stage II predictions folder, row ``i`` of token ``i``.

    Args:
        folder: the predictions folder.
        fix: what would mend it, appended to the message (e.g. the ``bev2pr vpr predict`` command).
        mmap: memory-map the array instead of reading it.

    Raises:
        PredictionsError: a missing file, an unreadable array, one that is not ``(N, D)`` floating-point with
            ``D > 0``, no token, or tokens and descriptors of different counts (files of two predictions).
    """
    folder = Path(folder)
    path = folder / DESCRIPTORS_FILE
    for p in (path, folder / TOKENS_FILE):
        if not p.is_file():
            raise PredictionsError(f"{folder} holds no Stage II predictions ({p} is missing){_hint(fix)}")
    try:
        desc = np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (OSError, ValueError, EOFError) as err:
        raise PredictionsError(f"{path} is not a readable .npy array ({err}){_hint(fix)}") from None
    if desc.ndim != 2 or not np.issubdtype(desc.dtype, np.floating) or desc.shape[1] == 0:
        raise PredictionsError(f"{path} must hold (N, D) floating-point descriptors, got {desc.dtype} "
                               f"{desc.shape}{_hint(fix)}")
    tokens = read_tokens(folder, fix)
    if not tokens:
        raise PredictionsError(f"{folder / TOKENS_FILE} lists no sample: the prediction saw no data{_hint(fix)}")
    if len(tokens) != len(desc):
        raise PredictionsError(f"{folder / TOKENS_FILE} lists {len(tokens)} tokens but {path} holds {len(desc)} "
                               f"descriptors: files of two predictions{_hint(fix)}")
    return desc, tokens


# --- Stage I BEV maps -----------------------------------------------------------------------------------------

def write_bev_map(folder: str | Path, token: str, probabilities: np.ndarray, classes: Sequence[str]) -> Path:
    """Write ``folder/<token>.png`` of a ``(len(classes), H, W)`` map of probabilities in ``[0, 1]``."""
    probs = np.asarray(probabilities)
    rgb = np.zeros((3, *probs.shape[-2:]), np.uint8)
    rgb[[CLASSES.index(c) for c in classes]] = np.round(np.clip(probs, 0, 1) * 255).astype(np.uint8)
    path = Path(folder) / f"{token}.png"
    write_image_atomic(path, rgb.transpose(1, 2, 0)[..., ::-1].copy(), strict=True)  # cv2 writes BGR
    return path


def read_bev_map(folder: str | Path, token: str, fix: str = "") -> np.ndarray:
    """``(3, H, W)`` float32 probabilities of ``folder/<token>.png``, channels in :data:`bev2pr.geometry.CLASSES`
    order (classes the model lacks are 0).

    Raises:
        PredictionsError: a missing or unreadable image.
    """
    path = Path(folder) / f"{token}.png"
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise PredictionsError(f"cannot read {path} (listed in {Path(folder) / TOKENS_FILE}){_hint(fix)}")
    return img[..., ::-1].transpose(2, 0, 1).astype(np.float32) / 255.0


__all__ = ["DESCRIPTORS_FILE", "TOKENS_FILE", "PredictionsError", "read_bev_map", "read_descriptors", "read_tokens",
           "write_bev_map", "write_descriptors", "write_tokens"]

"""Pictures of retrieval results: a query beside its top-k matches, each framed right (green) or wrong (red).

Images are RGB ``(H, W, 3)`` uint8 arrays of any size; each is scaled to one tile height. Knows no model
and no dataset: callers hand it the images and which matches are positives.
"""
from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from bev2pr.errors import Bev2prError

RIGHT, WRONG, QUERY = (40, 200, 80), (230, 50, 50), (255, 255, 255)
UNKNOWN = (150, 150, 150)  # a match whose rightness is not known (a query without a pose)


def _tile(image: np.ndarray, height: int, color: tuple[int, int, int], label: str, border: int) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise Bev2prError(f"images must be RGB (H, W, 3) uint8 arrays, got {image.shape} {image.dtype}")
    w = max(1, int(round(image.shape[1] * height / image.shape[0])))
    tile = cv2.resize(image, (w, height), interpolation=cv2.INTER_AREA)
    tile = cv2.copyMakeBorder(tile, border, border, border, border, cv2.BORDER_CONSTANT, value=color)
    if label:
        cv2.putText(tile, label, (border + 3, border + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3,
                    cv2.LINE_AA)
        cv2.putText(tile, label, (border + 3, border + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                    cv2.LINE_AA)
    return tile


def _text_width(text: str, scale: float) -> int:
    return cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0]


def text_band(lines: Sequence[str], width: int, colors: Sequence[tuple[int, int, int]] | None = None,
              scale: float = 0.4, line_height: int = 15, background: int = 255) -> np.ndarray:
    """An RGB ``(len(lines) · line_height + 5, width, 3)`` uint8 band with one line of text under another, black (or
    ``colors``, one per line) on white, each shrunk until it fits ``width`` (and cut short with ``...`` below a
    readable size): a caption that never overlaps. OpenCV's
    fonts draw ASCII only: other characters are drawn as ``?``."""
    band = np.full((len(lines) * line_height + 5, width, 3), background, np.uint8)
    colors = list(colors) if colors is not None else [(0, 0, 0)] * len(lines)
    for i, (text, color) in enumerate(zip(lines, colors)):
        text = text.encode("ascii", "replace").decode()
        s = scale
        while s > 0.3 and _text_width(text, s) > width - 6:
            s -= 0.02
        while len(text) > 3 and _text_width(text, s) > width - 6:  # too long at the smallest readable size: cut
            text = text[:-4] + "..."
        cv2.putText(band, text, (3, (i + 1) * line_height), cv2.FONT_HERSHEY_SIMPLEX, s, tuple(int(c) for c in color),
                    1, cv2.LINE_AA)
    return band


def framed(image: np.ndarray, height: int, color: tuple[int, int, int], border: int = 4) -> np.ndarray:
    """``image`` (RGB ``(H, W, 3)`` uint8) scaled to ``height`` pixels (aspect kept) in a frame of ``color``."""
    return _tile(image, height, color, "", border)


def draw_retrievals(query: np.ndarray, matches: Sequence[np.ndarray], correct: Sequence[bool | None],
                    labels: Sequence[str] | None = None, query_label: str = "query", height: int = 96,
                    border: int = 4) -> np.ndarray:
    """One RGB row: the query (white frame), then its matches in rank order, green if a positive, red if not.

    Args:
        query: the query image, ``(H, W, 3)`` uint8.
        matches: the retrieved images, nearest first.
        correct: for each match, whether it is a positive of the query (``None``: unknown, a grey frame).
        labels: a caption per match (default ``#1``, ``#2``…).
        height: tile height in pixels (widths keep each image's aspect ratio).
    """
    if len(matches) != len(correct):
        raise Bev2prError(f"one correct flag per match: {len(matches)} matches, {len(correct)} flags")
    labels = list(labels) if labels is not None else [f"#{i + 1}" for i in range(len(matches))]
    tiles = [_tile(query, height, QUERY, query_label, border)]
    tiles += [_tile(m, height, UNKNOWN if ok is None else RIGHT if ok else WRONG, lab, border)
              for m, ok, lab in zip(matches, correct, labels)]
    gap = np.zeros((tiles[0].shape[0], 6, 3), np.uint8)
    return np.hstack([t for pair in zip(tiles, [gap] * len(tiles)) for t in pair][:-1])


def stack_rows(rows: Sequence[np.ndarray], gap: int = 6) -> np.ndarray:
    """Rows of :func:`draw_retrievals` one above the other, padded to the widest."""
    width = max(r.shape[1] for r in rows)
    padded = [np.pad(r, ((0, gap), (0, width - r.shape[1]), (0, 0))) for r in rows]
    return np.vstack(padded)[:-gap] if gap else np.vstack(padded)

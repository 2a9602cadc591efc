"""bev2pr: BEV-enhanced visual place recognition with structural cues (BEV²PR, IROS 2024).

``bev2pr.load(checkpoint).describe(images, cameras)`` gives descriptors of your own images
(:mod:`bev2pr.app.describe`); the rest lives in the rooms below (``bev2pr.bev``, ``bev2pr.vpr``, ``bev2pr.data``,
``bev2pr.eval``, ``bev2pr.place`` …). Importing ``bev2pr`` loads no torch.
"""
from __future__ import annotations

import os
from typing import TYPE_CHECKING

__version__ = "0.1.0"

if TYPE_CHECKING:
    from bev2pr.app.describe import ImageDescriber


def load(checkpoint: str | os.PathLike, device: str | None = None, batch_size: int = 16) -> ImageDescriber:
    """The :class:`~bev2pr.app.describe.ImageDescriber` of a Stage II checkpoint of ``bev2pr vpr fit``:
    ``bev2pr.load(ckpt).describe(images, cameras=None)`` → ``(N, D)`` float32 descriptors.

    Args:
        checkpoint: the ``.ckpt`` file. device: torch device (default: ``cuda`` when there is one, else ``cpu``).
        batch_size: images per forward pass.

    Raises:
        CheckpointError: a missing or unreadable file, a Stage I or foreign checkpoint.
    """
    from bev2pr.app.describe import load as _load  # here: `import bev2pr` stays light

    return _load(checkpoint, device, batch_size)


__all__ = ["__version__", "load"]

"""What the LightningModules ask of their Trainer, safe on every rank."""
from __future__ import annotations

from pathlib import Path


def run_folder(trainer) -> Path | None:
    """The run folder of ``trainer``'s logger (``runs/<name>/version_<n>/``), or ``None`` without one (no logger,
    ``fast_dev_run``). Unlike ``Trainer.log_dir``, which broadcasts from rank zero and so hangs a DDP run when
    only rank zero asks, this involves no other process."""
    logger = trainer.logger
    if logger is None or trainer.fast_dev_run:  # fast_dev_run's DummyLogger answers any attribute
        return None
    folder = getattr(logger, "log_dir", None) or getattr(logger, "save_dir", None)
    return Path(folder) if folder else None

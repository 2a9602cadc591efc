"""Learning-rate schedules of both stages: a linear warm-up, then constant, cosine, step or linear decay.

A schedule is a plain dict (YAML: ``model.lr_schedule``), e.g. ``{name: cosine, warmup_epochs: 1,
min_factor: 0.01}``. It scales every parameter group's own learning rate (``lr`` and ``new_lr`` of Stage II
stay in their ratio) by the factor :func:`lr_factor` gives, once per optimiser step; epochs may be fractions.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from bev2pr.errors import Bev2prError

LR_SCHEDULES = ("constant", "cosine", "step", "linear")
_OPTIONS = {"name", "warmup_epochs", "min_factor", "step_epochs", "gamma"}


@dataclass(frozen=True)
class LRSchedule:
    """A learning-rate schedule over optimiser steps.

    Args:
        name: ``constant``, ``cosine`` (half a cosine from 1 to ``min_factor`` over the steps after the
            warm-up), ``step`` (× ``gamma`` every ``step_epochs``) or ``linear`` (1 to ``min_factor``).
        warmup_epochs: the factor rises linearly from ``1/(warm-up steps)`` to 1 over these epochs first.
        min_factor: the factor ``cosine`` and ``linear`` end at.
        step_epochs: ``step``: epochs between two decays.
        gamma: ``step``: the factor of each decay.
    """

    name: str = "constant"
    warmup_epochs: float = 0.0
    min_factor: float = 0.0
    step_epochs: float = 1.0
    gamma: float = 0.1

    def __post_init__(self) -> None:
        if self.name not in LR_SCHEDULES:
            raise Bev2prError(f"lr_schedule.name must be one of {', '.join(LR_SCHEDULES)}, got {self.name!r}")
        if self.warmup_epochs < 0 or self.step_epochs <= 0 or not 0 <= self.min_factor <= 1 or self.gamma <= 0:
            raise Bev2prError(f"lr_schedule needs warmup_epochs >= 0, step_epochs > 0, 0 <= min_factor <= 1 and "
                              f"gamma > 0, got {self}")

    @classmethod
    def from_options(cls, options: dict | None) -> LRSchedule | None:
        """The schedule of a ``lr_schedule`` option (``None``: no schedule)."""
        if options is None:
            return None
        if not isinstance(options, dict) or set(options) - _OPTIONS:
            extra = sorted(set(options) - _OPTIONS) if isinstance(options, dict) else options
            raise Bev2prError(f"lr_schedule takes {', '.join(sorted(_OPTIONS))}, got {extra!r}")
        return cls(**options)

    def factor(self, step: int, steps_per_epoch: int, total_steps: int | float) -> float:
        """The learning-rate factor before optimiser step ``step`` (0-based) of a fit of ``total_steps``."""
        warmup = round(self.warmup_epochs * steps_per_epoch)
        if step < warmup:
            return (step + 1) / warmup
        if self.name == "constant":
            return 1.0
        if self.name == "step":
            return self.gamma ** math.floor((step - warmup) / (self.step_epochs * steps_per_epoch))
        t = min(1.0, (step - warmup) / max(1, total_steps - warmup))
        shape = 0.5 * (1 + math.cos(math.pi * t)) if self.name == "cosine" else 1 - t
        return self.min_factor + (1 - self.min_factor) * shape


class ScheduleFactor:
    """The ``lr_lambda`` of :class:`torch.optim.lr_scheduler.LambdaLR` for a schedule: a callable object, so
    that the scheduler's ``state_dict`` (plain numbers) holds it and a resumed fit continues it."""

    def __init__(self, schedule: LRSchedule, steps_per_epoch: int, total_steps: int | float) -> None:
        self.options = {k: getattr(schedule, k) for k in _OPTIONS}
        self.steps_per_epoch, self.total_steps = int(steps_per_epoch), float(total_steps)

    def __call__(self, step: int) -> float:
        return LRSchedule(**self.options).factor(step, self.steps_per_epoch, self.total_steps)


def lr_scheduler_config(optimizer, options: dict | None, trainer) -> dict | None:
    """Lightning's ``lr_scheduler`` entry of ``configure_optimizers`` for the ``lr_schedule`` option, stepped
    every optimiser step, or ``None`` without a schedule (``trainer``: the module's, for the fit's length)."""
    import torch

    schedule = LRSchedule.from_options(options)
    if schedule is None:
        return None
    total = trainer.estimated_stepping_batches  # also sets num_training_batches
    if schedule.name in ("cosine", "linear") and not math.isfinite(total):
        raise Bev2prError(f"lr_schedule {schedule.name!r} decays over the whole fit: set trainer.max_epochs or "
                          f"trainer.max_steps (a fit bounded by max_time alone has no length)")
    batches = trainer.num_training_batches
    if math.isfinite(batches):
        per_epoch = math.ceil(batches / max(1, trainer.accumulate_grad_batches))
    else:  # an iterable dataset of unknown length
        per_epoch = total / trainer.max_epochs if math.isfinite(total) and trainer.max_epochs > 0 else 1
    fn = ScheduleFactor(schedule, max(1, round(per_epoch)), total)
    return {"scheduler": torch.optim.lr_scheduler.LambdaLR(optimizer, fn), "interval": "step", "frequency": 1}

"""Trivial per-frame tasks of a fixed duration, for measuring the engine's own overhead."""

from __future__ import annotations

import time

import numpy as np
from pydantic import Field

from schemas.params import TaskParams
from schemas.task import task


class TickParams(TaskParams):
    frame: int = 0
    stage: int = 0
    ms: float = Field(default=0.0, ge=0)


@task(version=1)
def tick_source(params: TickParams) -> np.ndarray:
    """A (16,) float32 array unique to the frame, after `ms` milliseconds of sleep."""
    if params.ms:
        time.sleep(params.ms / 1000.0)
    return np.full(16, params.frame, np.float32)


@task(version=1)
def tick(x: np.ndarray, params: TickParams) -> np.ndarray:
    """x + stage, after `ms` milliseconds of sleep."""
    if params.ms:
        time.sleep(params.ms / 1000.0)
    return x + np.float32(params.stage)

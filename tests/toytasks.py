"""Tiny deterministic tasks for engine tests (importable by dask workers as tests.toytasks)."""

from __future__ import annotations

import time

import numpy as np
from pydantic import Field

from schemas.edits import PoseKeyframe
from schemas.params import NoParams, TaskParams
from schemas.task import task


class SourceParams(TaskParams):
    frame: int = 0
    value: float = 1.0
    size: int = Field(default=8, ge=1)
    sleep_s: float = 0.0


@task(version=1)
def source(params: SourceParams) -> np.ndarray:
    """(size, size) float32 ramp scaled by value, offset by frame."""
    if params.sleep_s:
        time.sleep(params.sleep_s)
    ramp = np.arange(params.size * params.size, dtype=np.float32).reshape(params.size, params.size)
    return ramp * np.float32(params.value) + np.float32(params.frame)


class AddParams(TaskParams):
    k: float = 1.0
    sleep_s: float = 0.0


@task(version=1)
def add(x: np.ndarray, params: AddParams) -> np.ndarray:
    if params.sleep_s:
        time.sleep(params.sleep_s)
    return x + np.float32(params.k)


@task(version=1)
def sign(x: np.ndarray, params: NoParams) -> np.ndarray:
    """Same bytes for any positive input: what makes early cutoff observable."""
    return np.sign(x).astype(np.int8)


@task(version=1)
def total(xs: list[np.ndarray], params: NoParams) -> np.ndarray:
    return np.asarray([float(np.sum(x)) for x in xs], dtype=np.float64)


class StepParams(TaskParams):
    decay: float = 0.5


@task(version=1)
def chain_start(x: np.ndarray, keyframe: list[PoseKeyframe], params: StepParams) -> np.ndarray:
    """A chain's first state: the frame plus the keyframe's root translation, if any."""
    offset = np.float32(keyframe[0].root_translation[0]) if keyframe and keyframe[0].root_translation else np.float32(0)
    return x + offset


@task(version=1)
def chain_step(x: np.ndarray, prev: np.ndarray, params: StepParams) -> np.ndarray:
    return x + np.float32(params.decay) * prev


@task(version=1)
def pair(x: np.ndarray, params: NoParams) -> tuple[np.ndarray, np.ndarray]:
    return x.min(keepdims=True), x.max(keepdims=True)


@task(version=1)
def fails(x: np.ndarray, params: NoParams) -> np.ndarray:
    raise ValueError(f"x: expected nothing, got shape {x.shape}")

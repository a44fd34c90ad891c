"""The explicit table of pipeline stages, in order. Later stages append themselves here."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from flows.stages import Context
from flows.stages import ingest


@dataclass(frozen=True)
class Stage:
    name: str
    description: str
    build: Callable[[Context], bool]
    export: Callable[[Context, Path], list[Path]] | None = None
    metrics: Callable[[Context], dict[str, float]] | None = None


STAGES: tuple[Stage, ...] = (
    Stage("ingest", "decode frames; camera; contact sheet", ingest.build, ingest.export, ingest.metrics),
)


def stage_names() -> list[str]:
    return [s.name for s in STAGES]


def upto(name: str | None) -> tuple[Stage, ...]:
    """The stages up to and including `name` (all when None)."""
    if name is None:
        return STAGES
    names = stage_names()
    if name not in names:
        raise ValueError(f"unknown stage {name!r}; stages are {names}")
    return STAGES[: names.index(name) + 1]

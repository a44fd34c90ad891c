"""Metadata a task carries for the engine: an explicit version and the libraries it relies on.

`@task(version=2, libraries=("opencv-python-headless",))` only sets attributes on the
function; it registers nothing. Bump `version` when a task's results change for a reason
the code hash cannot see (a data file, a library's behaviour).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

F = TypeVar("F", bound=Callable[..., object])

VERSION_ATTR = "__reclothe_version__"
LIBRARIES_ATTR = "__reclothe_libraries__"


def task(*, version: int = 1, libraries: tuple[str, ...] = ()) -> Callable[[F], F]:
    if not isinstance(version, int) or version < 1:
        raise ValueError(f"task version must be a positive int, got {version!r}")

    def mark(fn: F) -> F:
        setattr(fn, VERSION_ATTR, version)
        setattr(fn, LIBRARIES_ATTR, tuple(libraries))
        return fn

    return mark


def task_version(fn: Callable[..., object]) -> int:
    return int(getattr(fn, VERSION_ATTR, 1))


def task_libraries(fn: Callable[..., object]) -> tuple[str, ...]:
    return tuple(getattr(fn, LIBRARIES_ATTR, ()))

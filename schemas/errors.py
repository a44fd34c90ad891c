"""Error types every layer raises, so the CLI can report them without a traceback."""

from __future__ import annotations

from pathlib import Path


class ReclotheError(Exception):
    """Base class of errors that are the user's to fix (bad input, bad spec, bad store)."""

    exit_code = 1


class InputError(ReclotheError, ValueError):
    """A task or a stage got an input of the wrong shape, dtype, range or content."""


class SpecError(ReclotheError):
    """A YAML spec or edits file does not validate.

    The message names the file, the field path and the offending value of every problem.
    """

    exit_code = 2

    def __init__(self, path: Path | str, problems: list[tuple[str, str, object]]):
        self.path = Path(path)
        self.problems = problems
        lines = [f"{self.path}: {len(problems)} problem(s)"]
        for loc, msg, value in problems:
            lines.append(f"  {loc or '<root>'}: {msg} (got {value!r})")
        super().__init__("\n".join(lines))


class UnknownSequenceError(ReclotheError):
    exit_code = 2

    def __init__(self, name: str, known: list[str], where: Path):
        self.name = name
        self.known = known
        shown = ", ".join(known) if known else "none"
        super().__init__(
            f"unknown sequence {name!r}: no {where / (name + '.yaml')}. "
            f"Known sequences: {shown}. For any video file use `reclothe augment --video PATH`."
        )


class StoreError(ReclotheError):
    """The store root is unusable (not writable, wrong format) or an artifact is missing."""

    exit_code = 2

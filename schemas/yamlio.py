"""YAML (de)serialisation of models, with validation errors that name file, field and value."""

from __future__ import annotations

from pathlib import Path
from typing import TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from schemas.errors import SpecError

M = TypeVar("M", bound=BaseModel)


def _problems(err: ValidationError) -> list[tuple[str, str, object]]:
    out = []
    for e in err.errors(include_url=False):
        loc = ".".join(str(p) for p in e.get("loc", ()))
        out.append((loc, e.get("msg", "invalid"), e.get("input")))
    return out


def parse_yaml(text: str, model: type[M], *, source: Path | str = "<string>") -> M:
    """Validate YAML text into `model`; raise SpecError naming `source` on any problem."""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "?"
        raise SpecError(source, [(where, f"not valid YAML: {getattr(exc, 'problem', exc)}", text[:0])]) from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise SpecError(source, [("", "expected a mapping at the top level", data)])
    try:
        return model.model_validate(data)
    except ValidationError as err:
        raise SpecError(source, _problems(err)) from None


def load_yaml(path: Path | str, model: type[M]) -> M:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise SpecError(path, [("", f"cannot read file: {exc.strerror or exc}", str(path))]) from None
    return parse_yaml(text, model, source=path)


def dump_yaml(obj: BaseModel) -> str:
    """YAML text of a model in field order, omitting unset optional (None) fields.

    Defaults are written out: discriminators such as `kind` must survive a round trip.
    """
    data = obj.model_dump(mode="json", exclude_none=True)
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=None)

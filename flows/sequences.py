"""Finding and loading sequences: `sequences/NAME.yaml`, or any video/image folder by path."""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

from schemas.edits import Edits
from schemas.errors import SpecError, UnknownSequenceError
from schemas.sequence import ImageFolderSource, SequenceSpec, SyntheticSource, VideoSource
from schemas.yamlio import load_yaml
from store.hashing import hash_struct

DEFAULT_DIR = "sequences"


def sequences_dir(given: str | os.PathLike[str] | None = None) -> Path:
    return Path(given or os.environ.get("RECLOTHE_SEQUENCES") or DEFAULT_DIR)


@dataclass(frozen=True)
class Sequence:
    """A validated spec plus where it lives: what every stage builder receives."""

    spec: SequenceSpec
    base_dir: Path
    edits: Edits
    edits_path: Path
    spec_path: Path | None = None

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def index_id(self) -> str:
        """The store's id of this sequence's index (by name and where its spec/footage is)."""
        if self.spec_path:
            where = str(self.spec_path.resolve())
        elif isinstance(self.spec.source, SyntheticSource):
            where = f"synthetic:{self.spec.source.recipe}"
        else:
            where = str(self.source_path())
        return hash_struct("sequence-index", self.name, where)

    def source_path(self) -> Path:
        src = self.spec.source
        if isinstance(src, (VideoSource, ImageFolderSource)):
            return self.spec.resolve(src.path, self.base_dir).resolve()
        raise ValueError(f"sequence {self.name!r} is synthetic: it has no source file")

    def with_edits(self, edits: Edits) -> "Sequence":
        return Sequence(self.spec, self.base_dir, edits, self.edits_path, self.spec_path)


def known(directory: Path) -> list[str]:
    if not directory.is_dir():
        return []
    return sorted(p.stem for p in directory.glob("*.yaml") if not p.name.endswith(".edits.yaml"))


def _edits_for(spec: SequenceSpec, base_dir: Path, stem: str) -> tuple[Edits, Path]:
    path = spec.resolve(spec.edits, base_dir) if spec.edits else base_dir / f"{stem}.edits.yaml"
    return (load_yaml(path, Edits) if path.exists() else Edits()), path


def load(name: str, directory: Path | None = None) -> Sequence:
    """`sequences/NAME.yaml` validated, with its edits; UnknownSequenceError lists the known ones."""
    directory = sequences_dir(directory)
    if not re.match(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$", name):
        raise UnknownSequenceError(name, known(directory), directory)
    path = directory / f"{name}.yaml"
    if not path.is_file():
        raise UnknownSequenceError(name, known(directory), directory)
    spec = load_yaml(path, SequenceSpec)
    if spec.name != name:
        raise SpecError(path, [("name", f"must match the file name {name!r}", spec.name)])
    edits, edits_path = _edits_for(spec, path.parent, path.stem)
    return Sequence(spec=spec, base_dir=path.parent, edits=edits, edits_path=edits_path, spec_path=path)


def from_path(path: str | os.PathLike[str], directory: Path | None = None) -> Sequence:
    """An ad-hoc sequence for a video file or an image folder; edits go to `sequences/<stem>.edits.yaml`."""
    p = Path(path).expanduser().resolve()
    stem = re.sub(r"[^A-Za-z0-9_.-]", "_", p.stem if p.is_file() else p.name) or "video"
    if not stem[0].isalnum():
        stem = "v" + stem
    source = ImageFolderSource(path=str(p)) if p.is_dir() else VideoSource(path=str(p))
    spec = SequenceSpec(name=stem, source=source)
    directory = sequences_dir(directory)
    edits, edits_path = _edits_for(spec, directory, stem)
    return Sequence(spec=spec, base_dir=directory, edits=edits, edits_path=edits_path, spec_path=None)

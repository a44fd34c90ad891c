"""A rich progress bar: nodes done / total, cache hits, time."""

from __future__ import annotations

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from flows.graph import Node


class RichProgress:
    def __init__(self, console: Console, label: str = "nodes") -> None:
        self.console = console
        self.label = label
        self._p: Progress | None = None
        self._task = None
        self.hits = 0
        self.done = 0

    def start(self, total: int) -> None:
        if total == 0:
            return
        if self._p is None:
            self._p = Progress(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.fields[hits]} cached"),
                TextColumn("[dim]{task.fields[current]}"),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
                console=self.console,
                transient=False,
            )
            self._p.start()
            self._task = self._p.add_task(self.label, total=total, hits=0, current="")
        else:
            self._p.update(self._task, total=(self._p.tasks[0].total or 0) + total)

    def advance(self, node: Node, hit: bool) -> None:
        if self._p is None:
            return
        self.done += 1
        self.hits += int(hit)
        self._p.update(self._task, advance=1, hits=self.hits, current=node.id)

    def stop(self) -> None:
        pass

    def close(self) -> None:
        if self._p is not None:
            self._p.update(self._task, current="")
            self._p.stop()
            self._p = None

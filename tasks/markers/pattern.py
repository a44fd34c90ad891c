"""The marker pattern of thesis §3.4.2: a grid of coloured square markers whose 3x3
neighbourhood codes identify every cell, under rotation and limited shear.

A *reading* is what a detector sees around a cell: the classes of the 9 cells of its 3x3
neighbourhood in the observed (row-major) order. Seen rotated by k * 90°, or on a suit
sheared by the body, the same neighbourhood reads in another order, or picks a neighbour
from the next column/row. The transforms:

- rotations r0..r3: reading position (dr, dc) -> grid offset rotated by k * 90°;
- shears (limited to one cell across the window): "h+"/"h-" slide the top row of the window
  one cell left/right and the bottom row the other way, offset (dr, dc + s * dr); "v+"/"v-"
  do the same to the columns, offset (dr + s * dc, dc); each also under the 4 rotations.

Uniqueness (checked exhaustively by `verify`): for every two different cells p, q with a
full neighbourhood, no rotated reading of p equals a rotated reading of q, and no sheared
(and rotated) reading of p equals a rotated reading of q — a sheared view may fail to be
recognised, but never identifies the wrong cell.

Generation is the thesis' brute force: fill the grid in scan-line order with random
classes, each candidate checked against all codes completed so far; a dead end backtracks a
little, and after `backtrack` failed cells the fill restarts from a new random seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task

OFFSETS = [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1)]
SHEARS = ("h+", "h-", "v+", "v-")


def _rot(o: tuple[int, int], k: int) -> tuple[int, int]:
    r, c = o
    for _ in range(k % 4):
        r, c = c, -r
    return r, c


def _shear(o: tuple[int, int], name: str) -> tuple[int, int]:
    r, c = o
    s = 1 if name.endswith("+") else -1
    return (r, c + s * r) if name[0] == "h" else (r + s * c, c)


def transforms(shears: tuple[str, ...]) -> tuple[list[tuple[tuple[int, int], ...]], list[tuple[tuple[int, int], ...]]]:
    """(identifying, all): lists of distinct offset maps, one offset per reading position.
    `identifying` are the 4 rotations; `all` adds each shear under each rotation."""
    ident = []
    for k in range(4):
        t = tuple(_rot(o, k) for o in OFFSETS)
        if t not in ident:
            ident.append(t)
    every = list(ident)
    for name in shears:
        for k in range(4):
            t = tuple(_rot(_shear(o, name), k) for o in OFFSETS)
            if t not in every:
                every.append(t)
    return ident, every


class PatternParams(TaskParams):
    rows: int = Field(default=20, ge=3, description="marker rows (thesis: 20)")
    cols: int = Field(default=20, ge=3, description="marker columns (thesis: 20)")
    classes: int = Field(default=3, ge=2, le=8, description="marker colour classes (thesis: 3)")
    shears: tuple[str, ...] = Field(default=SHEARS, description=f"limited shears a reading must survive, of {SHEARS}")
    seed: int = 0
    backtrack: int = Field(default=2000, ge=1, description="failed cells before a restart from a new random fill")
    restarts: int = Field(default=200, ge=1)

    def model_post_init(self, _ctx: object) -> None:
        bad = [s for s in self.shears if s not in SHEARS]
        if bad:
            raise ValueError(f"unknown shear(s) {bad}; allowed: {list(SHEARS)}")


@dataclass(frozen=True)
class Pattern:
    """`grid` (rows, cols) int8: the marker class of each cell, 0..classes-1; `classes`;
    `shears`: the shears its codes were made unique under; `restarts`: fills it took."""

    grid: np.ndarray
    classes: int
    shears: tuple[str, ...]
    restarts: int


def _readings(rows: int, cols: int, maps: list[tuple[tuple[int, int], ...]]) -> list[tuple[int, int, int, np.ndarray]]:
    """(cell p as flat index, transform index, completing cell, flat indices of its 9 cells)
    for every reading that lies inside the grid."""
    out = []
    for i in range(rows):
        for j in range(cols):
            for t, m in enumerate(maps):
                cells = [(i + dr, j + dc) for dr, dc in m]
                if all(0 <= a < rows and 0 <= b < cols for a, b in cells):
                    flat = np.array([a * cols + b for a, b in cells])
                    out.append((i * cols + j, t, int(flat.max()), flat))
    return out


def _code(grid_flat: np.ndarray, cells: np.ndarray, classes: int) -> int:
    v = 0
    for c in cells:
        v = v * classes + int(grid_flat[c])
    return v


def verify(grid: np.ndarray, classes: int, shears: tuple[str, ...]) -> list[str]:
    """Every violation of the uniqueness rule (empty: the pattern is valid), exhaustively."""
    rows, cols = grid.shape
    ident, every = transforms(shears)
    flat = grid.ravel()
    owner: dict[int, int] = {}
    problems = []
    for p, t, _, cells in _readings(rows, cols, ident):
        c = _code(flat, cells, classes)
        q = owner.setdefault(c, p)
        if q != p:
            problems.append(f"cells {divmod(q, cols)} and {divmod(p, cols)} share the rotated code {c}")
    for p, t, _, cells in _readings(rows, cols, every[len(ident):]):
        c = _code(flat, cells, classes)
        q = owner.get(c, p)
        if q != p:
            problems.append(f"a sheared reading of cell {divmod(p, cols)} reads as cell {divmod(q, cols)} (code {c})")
    return problems


@task(version=1)
def generate_pattern(params: PatternParams) -> Pattern:
    """A (rows, cols) grid of marker classes with unique 3x3 codes (see the module doc)."""
    rows, cols, k = params.rows, params.cols, params.classes
    ident, every = transforms(params.shears)
    n_ident = len(ident)
    by_cell: dict[int, list[tuple[int, bool, np.ndarray]]] = {}
    for p, t, done, cells in _readings(rows, cols, every):
        by_cell.setdefault(done, []).append((p, t < n_ident, cells))
    rng = np.random.default_rng(params.seed)
    n = rows * cols
    for attempt in range(params.restarts):
        grid = np.full(n, -1, np.int64)
        owner: dict[int, int] = {}  # rotated code -> cell
        sheared: dict[int, set[int]] = {}  # sheared code -> cells that read it
        placed: list[list[tuple[str, int, int]]] = [[] for _ in range(n)]  # undo log per cell
        options: list[list[int]] = [[] for _ in range(n)]
        i, fails = 0, 0
        options[0] = list(rng.permutation(k))
        while 0 <= i < n and fails < params.backtrack:
            if not options[i]:  # dead end: undo the previous cell and try its next class
                fails += 1
                grid[i] = -1
                i -= 1
                if i >= 0:
                    _undo(placed[i], owner, sheared)
                    grid[i] = -1
                continue
            grid[i] = options[i].pop()
            log: list[tuple[str, int, int]] = []
            ok = True
            for p, identifying, cells in by_cell.get(i, ()):
                c = _code(grid, cells, k)
                if identifying:
                    q = owner.get(c)
                    if (q is not None and q != p) or any(x != p for x in sheared.get(c, ())):
                        ok = False
                        break
                    if q is None:
                        owner[c] = p
                        log.append(("o", c, p))
                else:
                    q = owner.get(c)
                    if q is not None and q != p:
                        ok = False
                        break
                    if p not in sheared.setdefault(c, set()):
                        sheared[c].add(p)
                        log.append(("s", c, p))
            if not ok:
                _undo(log, owner, sheared)
                continue
            placed[i] = log
            i += 1
            if i < n:
                options[i] = list(rng.permutation(k))
        if i == n:
            g = grid.reshape(rows, cols).astype(np.int8)
            problems = verify(g, k, params.shears)
            if problems:  # cannot happen unless the incremental check is wrong
                raise AssertionError(f"generated pattern fails verification: {problems[:3]}")
            return Pattern(grid=g, classes=k, shears=tuple(params.shears), restarts=attempt)
    raise InputError(
        f"no {rows}x{cols} pattern of {k} classes unique under rotations and shears {list(params.shears)} "
        f"found in {params.restarts} restarts; use more classes, fewer shears, a smaller grid or more restarts"
    )


def _undo(log: list[tuple[str, int, int]], owner: dict[int, int], sheared: dict[int, set[int]]) -> None:
    for kind, c, p in reversed(log):
        if kind == "o":
            owner.pop(c, None)
        else:
            sheared[c].discard(p)
    log.clear()


class SuitColours(TaskParams):
    """Marker and suit colours (thesis: hues 90° apart, the suit's base told apart by its
    saturation). HSV with hue in degrees, saturation and value in [0, 1]."""

    marker_hues: tuple[float, ...] = Field(default=(0.0, 90.0, 180.0), description="one hue per marker class (°)")
    marker_saturation: float = Field(default=0.85, gt=0, le=1)
    marker_value: float = Field(default=0.85, gt=0, le=1)
    base_hue: float = Field(default=270.0, description="the suit's base colour (°), the fourth hue 90° from the others")
    base_saturation: float = Field(default=0.35, ge=0, le=1)
    base_value: float = Field(default=0.75, gt=0, le=1)


def hsv_to_rgb(h_deg: float, s: float, v: float) -> np.ndarray:
    """(3,) float32 sRGB in [0, 1]."""
    h = (h_deg % 360.0) / 60.0
    c = v * s
    x = c * (1 - abs(h % 2 - 1))
    r, g, b = [(c, x, 0), (x, c, 0), (0, c, x), (0, x, c), (x, 0, c), (c, 0, x)][int(h) % 6]
    m = v - c
    return np.array([r + m, g + m, b + m], np.float32)


class TextureParams(TaskParams):
    cell_px: int = Field(default=32, ge=4, description="texture pixels per grid cell")
    marker_frac: float = Field(default=0.55, gt=0, lt=1, description="side of a square marker as a fraction of its cell (the rest is gap)")
    colours: SuitColours = SuitColours()


@task(version=1)
def pattern_texture(pattern: Pattern, params: TextureParams) -> dict[str, np.ndarray]:
    """The suit texture: `rgb` (rows * cell_px, cols * cell_px, 3) float32 sRGB in [0, 1], and
    `classes` the same size int8: the marker class under each texel, -1 for the base."""
    col = params.colours
    if len(col.marker_hues) < pattern.classes:
        raise InputError(f"the pattern has {pattern.classes} marker classes but colours give {len(col.marker_hues)} hues")
    rows, cols = pattern.grid.shape
    n = params.cell_px
    side = max(1, round(params.marker_frac * n))
    a = (n - side) // 2
    cell = np.full((n, n), False)
    cell[a : a + side, a : a + side] = True
    classes = np.where(np.tile(cell, (rows, cols)), np.repeat(np.repeat(pattern.grid, n, axis=0), n, axis=1), -1).astype(np.int8)
    palette = np.stack([hsv_to_rgb(col.base_hue, col.base_saturation, col.base_value)]
                       + [hsv_to_rgb(h, col.marker_saturation, col.marker_value) for h in col.marker_hues[: pattern.classes]])
    return {"rgb": palette[classes.astype(np.int64) + 1], "classes": classes}

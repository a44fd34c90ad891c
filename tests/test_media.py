"""The browser-playable previews: pieces encoded once, joined, re-encoded only where frames change."""

from __future__ import annotations

import numpy as np

from flows.media import PIECE, write_mp4s
from tests.test_ingest import read_all


def _frame(i: int, h: int = 48, w: int = 64) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w]
    img = np.zeros((h, w, 3), np.float64)  # smooth (4:2:0 chroma keeps it) and different in every frame
    img[..., 0] = 128 + 90 * np.sin(x / 9.0 + i / 4.0)
    img[..., 1] = 128 + 90 * np.cos(y / 7.0 - i / 6.0)
    img[..., 2] = 128 + 60 * np.sin((x + y) / 11.0)
    return img.astype(np.uint8)


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(255.0 ** 2 / max(np.mean((a.astype(float) - b.astype(float)) ** 2), 1e-9)))


def test_videos_are_joined_from_pieces_and_an_edit_re_encodes_only_its_pieces(tmp_path):
    n = 2 * PIECE + 10
    frames = {f"d{i}": _frame(i) for i in range(n)}
    loads: list[str] = []

    def load(d: str) -> np.ndarray:
        loads.append(d)
        return frames[d]

    out = tmp_path / "it's out"  # a quote in the path: the pieces' list quotes it
    out.mkdir()
    a, b = out / "a.mp4", out / "b.mp4"
    digests = [f"d{i}" for i in range(n)]
    write_mp4s([(a, digests, load), (b, digests[::-1], load)], 25.0)
    got = read_all(a)
    assert len(got) == n and min(_psnr(g, _frame(i)) for i, g in enumerate(got)) > 30
    assert all(_psnr(g, _frame(i)) > _psnr(g, _frame(i + 1)) + 3 for i, g in enumerate(got))  # in order, none lost at a join
    assert len(read_all(b)) == n and _psnr(read_all(b)[0], _frame(n - 1)) > 30
    assert len(loads) == 2 * n and len(list((out / ".pieces" / "a").glob("*.ts"))) == 3
    loads.clear()
    write_mp4s([(a, digests, load), (b, digests[::-1], load)], 25.0)
    assert loads == []  # the same frames: nothing encoded
    # frames of the second piece change: only that piece of `a` is encoded again
    frames["e"] = _frame(999)
    edited = digests[:PIECE + 3] + ["e"] + digests[PIECE + 4:]
    write_mp4s([(a, edited, load)], 25.0)
    assert sorted(set(loads)) == sorted(set(edited[PIECE:2 * PIECE]))
    got = read_all(a)
    assert len(got) == n and _psnr(got[PIECE + 3], _frame(999)) > 30 and _psnr(got[PIECE + 4], _frame(PIECE + 4)) > 30
    assert _psnr(got[5], _frame(5)) > 30 and len(list((out / ".pieces" / "a").glob("*.ts"))) == 3  # the stale piece is gone

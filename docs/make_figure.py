"""Regenerate the README picture: a synthetic clip through `reclothe augment --stage ingest`.

    .venv/bin/python docs/make_figure.py
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

W, H, N = 640, 360, 48


def frame(i: int) -> np.ndarray:
    """BGR: a jumping-jack stick figure in a lit room."""
    y = np.linspace(0, 1, H)[:, None, None]
    img = (np.array([70, 90, 120]) * (1 - y) + np.array([40, 50, 60]) * y).astype(np.float32)
    img = np.repeat(img, W, axis=1)
    img[int(H * 0.78):] = (55, 75, 95)
    phase = 0.5 - 0.5 * np.cos(2 * np.pi * i / 16)
    cx, hip, neck = W // 2 + int(40 * np.sin(2 * np.pi * i / N)), int(H * 0.55), int(H * 0.30)
    arm = np.radians(20 + 140 * phase)
    leg = np.radians(5 + 25 * phase)
    col = (60, 60, 200)
    pts = lambda a, L, o: (int(o[0] + L * np.sin(a)), int(o[1] + L * np.cos(a)))  # noqa: E731
    cv2.ellipse(img, (cx, int(H * 0.80)), (50, 8), 0, 0, 360, (35, 45, 55), -1, cv2.LINE_AA)
    cv2.line(img, (cx, neck), (cx, hip), col, 14, cv2.LINE_AA)
    for s in (-1, 1):
        cv2.line(img, (cx, neck + 6), pts(s * arm, 70, (cx, neck + 6)), col, 9, cv2.LINE_AA)
        cv2.line(img, (cx, hip), pts(s * leg, 105, (cx, hip)), (90, 50, 40), 11, cv2.LINE_AA)
    cv2.circle(img, (cx, neck - 22), 16, (140, 170, 220), -1, cv2.LINE_AA)
    return np.clip(img, 0, 255).astype(np.uint8)


def main() -> None:
    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as tmp:
        clip = Path(tmp) / "jumping_jacks.avi"
        w = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"MJPG"), 24, (W, H))
        for i in range(N):
            w.write(frame(i))
        w.release()
        subprocess.run([str(Path(sys.executable).with_name("reclothe")), "augment", "--video", str(clip), "--stage", "ingest",
                        "--store", f"{tmp}/store", "--out", f"{tmp}/out", "--scheduler", "sync", "-q"], check=True)
        sheet = cv2.imread(f"{tmp}/out/jumping_jacks/ingest/contact_sheet.png")
        cv2.imwrite(str(root / "docs" / "images" / "ingest_contact_sheet.png"), sheet, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print("wrote docs/images/ingest_contact_sheet.png")


if __name__ == "__main__":
    main()

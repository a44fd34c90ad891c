"""Regenerate the README pictures from the yoga-small sequence.

    .venv/bin/python docs/make_figure.py
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

import cv2


def main() -> None:
    root = Path(__file__).resolve().parents[1]
    images = root / "docs" / "images"
    images.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([str(Path(sys.executable).with_name("reclothe")), "augment", "yoga-small",
                        "--sequences", str(root / "sequences"), "--store", f"{tmp}/store", "--out", f"{tmp}/out", "-q",
                        "--stage", "synth"],  # the frames and their truth: nothing later is pictured
                       check=True)
        for src, dst in (("ingest/contact_sheet.png", "yoga_small_frames.png"), ("synth/truth_sheet.png", "yoga_small_truth.png")):
            im = cv2.imread(f"{tmp}/out/yoga-small/{src}")
            im = cv2.resize(im, (im.shape[1] * 3 // 4, im.shape[0] * 3 // 4), interpolation=cv2.INTER_AREA)
            cv2.imwrite(str(images / dst), im, [cv2.IMWRITE_PNG_COMPRESSION, 9])
            print(f"wrote docs/images/{dst}")


if __name__ == "__main__":
    main()

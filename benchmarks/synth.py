"""Rendering speed of the synthetic surveys (issue 4): frames per second for demo and lab.

    .venv/bin/python benchmarks/synth.py [--frames-demo 150] [--frames-lab 120]

Both scenes are rendered in this one process run (side by side, the machine is
noisy); the figures are wall-clock frames/s of the whole per-frame loop (render,
effects, ground truth, MP4 encoding) and the scene build time.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from lampflow.synth import write_survey


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames-demo", type=int, default=150)
    ap.add_argument("--frames-lab", type=int, default=120)
    a = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for scene, n in (("demo", a.frames_demo), ("lab", a.frames_lab)):
            t0 = time.perf_counter()
            write_survey(scene, Path(tmp) / scene, seed=0, frames=n)
            total = time.perf_counter() - t0
            tm = write_survey.last_timing
            rows.append((scene, n, tm["build_s"], tm["render_s"], tm["fps"], total))
    print(f"{'scene':<8}{'frames':>7}{'build s':>9}{'render s':>10}{'frames/s':>10}{'total s':>9}")
    for scene, n, b, r, fps, tot in rows:
        print(f"{scene:<8}{n:>7}{b:>9.2f}{r:>10.2f}{fps:>10.2f}{tot:>9.2f}")
    print(f"lab/demo frames/s ratio: {rows[1][4] / rows[0][4]:.2f}")


if __name__ == "__main__":
    main()

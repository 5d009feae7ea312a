"""Test-only stages for the engine tests (the shipped pipeline lists only real stages)."""
import json
import os
import time
from pathlib import Path

import numpy as np
import pandas as pd

from lampflow.artifacts import ArrayTree


def load_note(path: Path):
    """Toy source loader: the text of a file."""
    return path.read_text(), [path]


def brightness(frame, params):
    # test-only side channel: lets the concurrency test count how often each frame is computed
    log = os.environ.get("LAMPFLOW_TOY_LOG")
    if log:
        with open(log, "a") as fh:
            fh.write(f"{float(frame.mean()):.6f}\n")
    time.sleep(params["sleep_s"])
    return {"stats": pd.DataFrame({"mean": [float(frame.mean()) * params["gain"]],
                                   "max": [int(frame.max())]})}


def summary(stats, frame_poses, note, params):
    time.sleep(params["sleep_s"])
    table = pd.DataFrame({"n_frames": [len(stats)], "mean_of_means": [float(stats["mean"].mean())],
                          "n_posed": [len(frame_poses)]})
    doc = {"rows": len(stats), "note": note.strip(), "label": params["label"]}
    return {"table": table, "report": {"summary.json": json.dumps(doc, sort_keys=True).encode(),
                                       "sub/means.csv": stats.to_csv(index=False).encode()}}


def timing(records, table, params):
    """Volatile toy stage: a page built from the cache's metadata records."""
    e = records["entries"]
    doc = {"entries": len(e), "stages": sorted(e.stage.unique().tolist()), "frames_timed": len(records["frames"]),
           "total_seconds": float(e.seconds.sum())}
    return {"report": {"timing/records.json": json.dumps(doc, sort_keys=True).encode()}}

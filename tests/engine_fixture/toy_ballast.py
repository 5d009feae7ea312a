"""Test-only stages: ``ballast`` gives each frame an array of ``mb`` MiB whose values
depend on the frame (and a one-row table); ``reader`` checks it got its own frame's
array; ``show`` (volatile) reads the table at every publish."""
import numpy as np
import pandas as pd

from lampflow.artifacts import ArrayTree


def ballast(frame, params):
    n = int(params["mb"] * (1 << 20)) // 8
    level = float(frame.mean())
    big = np.full(n, level)           # touched pages: real RSS
    big[::4096] += np.arange(len(big[::4096]))
    return {"arrays": ArrayTree({"big": big}, attrs={"": {"level": level}}),
            "info": pd.DataFrame({"level": [level]})}


def reader(frame, arrays, params):
    big = arrays["big"]
    return {"sums": pd.DataFrame({"level": [float(frame.mean())], "stored_level": [arrays.attrs[""]["level"]],
                                  "first": [float(big[0])], "n": [len(big)]})}


def show(info, sums, params):
    return {"report": {"show.txt": f"{len(info)} frames, {len(sums)} sums\n"}}

"""Test-only stages: ``ballast`` gives each frame an array of ``mb`` MiB whose values
depend on the frame; ``reader`` checks it got its own frame's array."""
import numpy as np
import pandas as pd

from lampflow.artifacts import ArrayTree


def ballast(frame, params):
    n = int(params["mb"] * (1 << 20)) // 8
    level = float(frame.mean())
    big = np.full(n, level)           # touched pages: real RSS
    big[::4096] += np.arange(len(big[::4096]))
    return {"arrays": ArrayTree({"big": big}, attrs={"": {"level": level}})}


def reader(frame, arrays, params):
    big = arrays["big"]
    return {"sums": pd.DataFrame({"level": [float(frame.mean())], "stored_level": [arrays.attrs[""]["level"]],
                                  "first": [float(big[0])], "n": [len(big)]})}

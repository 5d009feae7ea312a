"""Test-only per-frame zarr stage (its own code file, for the code-change test)."""
import numpy as np

from lampflow.artifacts import ArrayTree


def histogram(frame, stats, params):
    h, _ = np.histogram(frame, bins=params["bins"], range=(0, 256))
    tree = ArrayTree({"hist": h.astype(np.int64)}, attrs={"": {"mean": float(stats["mean"].iloc[0])}})
    return {"hist": tree}

"""Test-only stage: what a task sees of the thread caps of its process (tests/test_engine.py)."""
import os
import time

import pandas as pd


def probe(frame, params):
    import cv2
    import numba
    import zarr

    from lampflow import cache

    time.sleep(float(params["sleep_s"]))
    return {"threads": pd.DataFrame({
        "pid": [os.getpid()],
        "cv2": [cv2.getNumThreads()],
        "zarr": [int(zarr.config.get("threading.max_workers") or 0)],
        "io": [cache._IO_THREADS[0]],
        "numba": [int(numba.config.NUMBA_NUM_THREADS)],           # read from the environment at import
        "openblas_env": [int(os.environ.get("OPENBLAS_NUM_THREADS", "0"))]})}

"""Where the project's shared reference data lies (the gbXML schema and samples, L3D files,
ceiling photos, the paper): ``../shared`` beside the checkout in the workplace layout.

A fresh clone elsewhere (CI clones into a temporary directory) finds it through
``$LAMPFLOW_SHARED``, or at the workplace's fixed location ``/work/shared``.
"""
from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
WORKPLACE_SHARED = Path("/work/shared")


def shared_dir() -> Path:
    """The shared data directory; FileNotFoundError naming every place looked at."""
    env = os.environ.get("LAMPFLOW_SHARED")
    looked = ([Path(env)] if env else []) + [REPO.parent / "shared", WORKPLACE_SHARED]
    for d in looked:
        if (d / "gbxml").is_dir():
            return d
    raise FileNotFoundError("shared reference data not found (set LAMPFLOW_SHARED); looked in "
                            + ", ".join(str(d) for d in looked))

"""Test-only source loader and volatile page (tests/test_engine.py: a warm rerun runs neither)."""
import json
from pathlib import Path


def load_note(path: Path):
    """Toy source loader: the text of a file."""
    return path.read_text(), [path]


def timing(records, table, params):
    """Volatile toy page: a function of the cache's records."""
    e = records["entries"]
    doc = {"entries": len(e), "seconds": [float(v) for v in e.sort_values("key").seconds],
           "cache_bytes": int(records["cache_bytes"]), "rows": int(table.n_frames.iloc[0])}
    return {"report": {"timing/records.json": json.dumps(doc, sort_keys=True).encode()}}

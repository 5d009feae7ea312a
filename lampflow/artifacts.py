"""In-memory artifact types exchanged between stages (docs/CONTRACTS.md §1).

``ArrayTree`` is the in-memory form of a zarr group: a flat mapping of
'/'-separated array paths to numpy arrays, with JSON-able attributes per group
path ("" is the root). The engine converts it to and from zarr v3; stages never
touch zarr.
"""
from __future__ import annotations

from typing import Any, Iterator

import numpy as np


class ArrayTree(dict):
    """``{"models/m1/points": ndarray, ...}`` plus ``attrs = {"": {...}, "models/m1": {...}}``."""

    def __init__(self, *args, attrs: dict[str, dict[str, Any]] | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self.attrs: dict[str, dict[str, Any]] = {k: dict(v) for k, v in (attrs or {}).items()}

    def __setitem__(self, key: str, value) -> None:
        super().__setitem__(key.strip("/"), np.asarray(value))

    def group_attrs(self, path: str) -> dict[str, Any]:
        """Attributes of group ``path`` (created empty on first use)."""
        return self.attrs.setdefault(path.strip("/"), {})

    def subtree(self, prefix: str) -> "ArrayTree":
        """The arrays and attrs under ``prefix`` with the prefix removed."""
        p = prefix.strip("/") + "/"
        sub = ArrayTree({k[len(p):]: v for k, v in self.items() if k.startswith(p)})
        for k, v in self.attrs.items():
            if k == p[:-1]:
                sub.attrs[""] = dict(v)
            elif k.startswith(p):
                sub.attrs[k[len(p):]] = dict(v)
        return sub

    def groups(self, prefix: str = "") -> Iterator[str]:
        """Names of the direct child groups of ``prefix`` (sorted)."""
        p = prefix.strip("/")
        p = p + "/" if p else ""
        names = {k[len(p):].split("/", 1)[0] for k in list(self) + list(self.attrs)
                 if k.startswith(p) and "/" in k[len(p):]}
        return iter(sorted(names))

    @property
    def nbytes(self) -> int:
        return int(sum(v.nbytes for v in self.values()))


def to_jsonable(obj: Any) -> Any:
    """Convert numpy scalars/arrays (and nested containers) to plain Python for attrs/JSON."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    return obj

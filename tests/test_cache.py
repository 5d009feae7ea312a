"""Tests of lampflow/cache.py's zarr reader: arrays in the cache's own layout are read without
zarr's metadata class (``_own_layout``), with the values zarr's own reader gives; every other
layout goes through zarr's metadata class, also with zarr's values."""
from __future__ import annotations

import json

import numpy as np
import pytest
import zarr
from zarr.storage import LocalStore

from lampflow import cache as C
from lampflow.artifacts import ArrayTree

DTYPES = ("bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64",
          "float16", "float32", "float64")


def _zoo() -> ArrayTree:
    rng = np.random.default_rng(1)
    t = ArrayTree(attrs={"": {"a": 1}, "g": {"b": [1, 2]}})
    for dt in DTYPES:
        t[f"g/{dt}"] = (rng.random((7, 5)) * 100).astype(dt)
        t[f"h/{dt}_0d"] = np.asarray(rng.random() * 100).astype(dt)
        t[f"h/{dt}_empty"] = np.zeros((0, 3), dt)
    t["f/nan"] = np.array([np.nan, np.inf, -np.inf, 1.5], np.float32)
    return t


def _arrays(path):
    """{key: (its document, the _StoredArray the reader makes)} of every array of a store."""
    store = LocalStore(str(path), read_only=True)
    out = {}
    for doc_path in sorted(path.rglob("zarr.json")):
        doc = json.loads(doc_path.read_text())
        if doc["node_type"] == "array":
            key = doc_path.parent.relative_to(path).as_posix()
            out[key] = (doc, C._StoredArray(store, key, doc))
    return out


@pytest.mark.parametrize("codec", ["zstd-1", "none", "blosc-lz4-5-shuffle"])
def test_own_layout_is_read_directly_with_zarrs_values(tmp_path, codec):
    tree = _zoo()
    C.write_zarr(tmp_path / "s.zarr", tree, codec=codec)
    arrays = _arrays(tmp_path / "s.zarr")
    assert len(arrays) == len(tree)
    for key, (doc, a) in arrays.items():
        ref = zarr.open_array(store=LocalStore(str(tmp_path / "s.zarr"), read_only=True), path=key, mode="r")[...]
        got = a[...]
        assert got.dtype == ref.dtype == tree[key].dtype and got.shape == ref.shape == a.shape
        assert got.tobytes() == np.asarray(ref).tobytes() == tree[key].tobytes() and got.flags.writeable
        # the direct path: every non-empty array (an empty one has a chunk shape of 1s: zarr's reader)
        assert (a.own is not None) == (tree[key].size > 0), key
    lazy = C.read_zarr(tmp_path / "s.zarr", lazy=True)
    assert sorted(lazy) == sorted(tree) and lazy.attrs == tree.attrs
    for k in tree:
        assert lazy[k].tobytes() == tree[k].tobytes() and lazy[k].dtype == tree[k].dtype


def test_other_layouts_are_read_by_zarrs_metadata_class(tmp_path, monkeypatch):
    """Documents the cache does not write — several chunks, '.'-separated chunk keys,
    big-endian bytes, an extra codec, dimension names — are not taken for its own layout, and
    read back zarr's values."""
    data = (np.random.default_rng(2).random((16, 6)) * 1000).astype(np.int32)
    root = zarr.open_group(tmp_path / "o.zarr", mode="w", zarr_format=3)
    from zarr.codecs import BytesCodec, Crc32cCodec, ZstdCodec
    root.create_array("chunked", shape=data.shape, dtype=data.dtype, chunks=(4, 6), fill_value=0)[...] = data
    root.create_array("dotkeys", shape=data.shape, dtype=data.dtype, chunks=data.shape,
                      chunk_key_encoding={"name": "default", "separator": "."})[...] = data
    root.create_array("bigend", shape=data.shape, dtype=data.dtype, chunks=data.shape,
                      serializer=BytesCodec(endian="big"))[...] = data
    root.create_array("crc", shape=data.shape, dtype=data.dtype, chunks=data.shape,
                      compressors=[ZstdCodec(level=1), Crc32cCodec()])[...] = data
    root.create_array("named", shape=data.shape, dtype=data.dtype, chunks=data.shape,
                      dimension_names=["y", "x"])[...] = data
    arrays = _arrays(tmp_path / "o.zarr")
    assert sorted(arrays) == ["bigend", "chunked", "crc", "dotkeys", "named"]
    for key, (doc, a) in arrays.items():
        assert a.own is None and C._own_layout(doc) is None, key
    back = C.read_zarr(tmp_path / "o.zarr")
    for key in arrays:
        assert back[key].dtype == data.dtype and np.array_equal(back[key], data), key
    # the same document with only the chunk grid made one chunk is the cache's own layout again
    doc = dict(arrays["chunked"][0], chunk_grid={"name": "regular", "configuration": {"chunk_shape": [16, 6]}})
    assert C._own_layout(doc) == ((16, 6), np.dtype(np.int32), "zstd", 0)
    assert C._own_layout(dict(doc, fill_value=0.5)) is None           # a float fill for an int dtype
    assert C._own_layout(dict(doc, data_type="complex64")) is None


def _files(d) -> dict[str, bytes]:
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("codec", ["zstd-1", "none", "blosc-lz4-5-shuffle"])
def test_own_layout_writes_zarrs_own_files(tmp_path, codec):
    """Arrays in the cache's own layout are written without zarr's metadata class and codec
    pipeline (``_own_write``) — byte for byte the files zarr's own API writes; arrays in any
    other layout (no elements, big-endian, complex) still go through zarr's classes."""
    tree = _zoo()
    tree["be/f8"] = np.arange(5, dtype=">f8")
    tree["be/i2"] = np.arange(6, dtype=">i2").reshape(2, 3)
    tree["c/c8"] = (np.arange(3) + 1j).astype(np.complex64)
    plan = dict((k, m) for k, _, m in C._plan_write(tree, codec)[1])
    own = sorted(k for k, m in plan.items() if isinstance(m, C._OwnWrite))
    assert own == sorted(k for k, v in tree.items() if v.size and v.dtype.kind in "biuf" and v.dtype.isnative)
    assert len(own) == 2 * len(DTYPES) + 1
    for group in ("", "frame_3"):
        zarr_own, ours = tmp_path / f"z{group}", tmp_path / f"o{group}"
        if group:
            C._run_async(C._write_zarr_async(zarr_own, ArrayTree(), "", C.zarr_codec(codec)))
            C.write_zarr(ours, ArrayTree(), codec=codec)
        C._run_async(C._write_zarr_async(zarr_own, tree, group, C.zarr_codec(codec)))
        C.write_zarr(ours, tree, group=group, codec=codec)
        want, got = _files(zarr_own), _files(ours)
        assert sorted(got) == sorted(want) and [k for k in want if got[k] != want[k]] == []
        back = C.read_zarr(ours, group)
        for k, v in tree.items():
            assert back[k].dtype == v.dtype.newbyteorder("=") and np.array_equal(back[k], v, equal_nan=True), k

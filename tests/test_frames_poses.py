"""Frame sources, TUM poses and their interpolation, and the cache's array/table formats."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from conftest import make_tiny_survey
from lampflow.artifacts import ArrayTree
from lampflow.cache import read_output, read_zarr, write_output, write_zarr
from lampflow.errors import InputError
from lampflow.frames import open_frame_source
from lampflow.poses import interpolate, read_tum, write_tum
from lampflow.transforms import compose, invert, pose_from_tq, pose_to_tq


def test_video_batches_read_the_same_frames_as_one_sequential_pass(tmp_path):
    s = make_tiny_survey(tmp_path / "v", n_frames=50)
    src = open_frame_source({"video": "frames.mp4"}, s.parent, s)
    assert len(src.times) == 50 and src.times[1] == pytest.approx(1 / 30)
    whole = {fid: img for fid, img, _ in src.read(range(50))}
    for start in (0, 7, 23, 41):                     # batches start mid-stream (seek)
        for fid, img, reason in src.read(range(start, min(50, start + 9))):
            assert reason == "" and np.array_equal(img, whole[fid]), fid
    strided = open_frame_source({"video": "frames.mp4", "stride": 3}, s.parent, s)
    assert list(strided.frame_ids[:4]) == [0, 3, 6, 9]
    for fid, img, _ in strided.read(strided.frame_ids[5:9]):
        assert np.array_equal(img, whole[fid])
    assert whole[0].ndim == 2 and whole[0].dtype == np.uint8      # greyscale


def test_truncated_video_yields_undecodable_frames(tmp_path):
    s = make_tiny_survey(tmp_path / "t", n_frames=60)
    src = open_frame_source({"video": "frames.mp4"}, s.parent, s)
    got = list(src.read([55, 58, 59, 60, 61]))       # 60, 61 lie past the end: as after a truncated copy
    assert [r for _, _, r in got] == ["", "", "", "undecodable", "undecodable"]


def test_image_folder_with_named_timestamps(tmp_path):
    d = tmp_path / "imgs"
    d.mkdir()
    for i in (1, 2, 10):                             # natural sort: 1, 2, 10 (not 1, 10, 2)
        cv2.imwrite(str(d / f"img{i}.png"), np.full((8, 8, 3), i, np.uint8))
    (tmp_path / "times.csv").write_text("filename,t\nimg1.png,0.5\nimg2.png,0.6\nimg10.png,0.9\n")
    src = open_frame_source({"images": "imgs", "timestamps": "times.csv", "t0": 1.0}, tmp_path, tmp_path / "s.yaml")
    assert [f.name for f in src.files] == ["img1.png", "img2.png", "img10.png"]
    assert np.allclose(src.times, [1.5, 1.6, 1.9])
    vals = [int(img[0, 0]) for _, img, _ in src.read([0, 1, 2])]
    assert vals == [1, 2, 10]
    (tmp_path / "bad.csv").write_text("img1.png 0.5\nimg3.png 0.6\n")
    with pytest.raises(InputError, match="img3.png"):
        open_frame_source({"images": "imgs", "timestamps": "bad.csv"}, tmp_path, tmp_path / "s.yaml")


def test_interpolation_is_linear_and_slerp(tmp_path):
    R0, R1 = Rotation.from_euler("z", 0, degrees=True), Rotation.from_euler("z", 90, degrees=True)
    tq = np.array([[0, 0, 0, *R0.as_quat()], [2, 4, 0, *R1.as_quat()], [2, 4, 1, *R1.as_quat()]])
    write_tum(tmp_path / "p.tum", np.array([10.0, 11.0, 12.0]), tq)
    traj = read_tum(tmp_path / "p.tum")
    out, ok, reason = interpolate(traj, np.array([9.0, 10.25, 11.5, 12.5]), max_gap_s=2.0)
    assert list(ok) == [False, True, True, False] and reason[0] == "before_poses" and reason[3] == "after_poses"
    assert np.allclose(out[1, :3], [0.5, 1.0, 0.0])
    assert Rotation.from_quat(out[1, 3:]).as_euler("zyx", degrees=True)[0] == pytest.approx(22.5)
    assert np.allclose(out[2, :3], [2, 4, 0.5])


def test_pose_gap_detection_names_the_line(tmp_path):
    t = np.array([0.0, 0.5, 1.0, 4.0, 4.5])
    tq = np.tile([0, 0, 0, 0, 0, 0, 1.0], (5, 1))
    write_tum(tmp_path / "g.tum", t, tq)
    traj = read_tum(tmp_path / "g.tum")
    with pytest.raises(InputError) as exc:
        interpolate(traj, np.array([0.2, 2.0]), max_gap_s=1.5)
    assert exc.value.line == 5 and "gap of 3.00 s" in str(exc.value)      # header line + 4th pose
    _, ok, reason = interpolate(traj, np.array([0.2, 2.0, 4.2]), max_gap_s=1.5, on_gap="skip")
    assert list(ok) == [True, False, True] and reason[1] == "pose_gap"


def test_extrinsic_composition_round_trip():
    T_W_D = pose_from_tq([1, 2, 3, *Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_quat()])
    T_D_C = pose_from_tq([0.1, -0.05, 0.2, *Rotation.from_euler("y", -90, degrees=True).as_quat()])
    T_W_C = compose(T_W_D, T_D_C)
    assert np.allclose(compose(T_W_C, invert(T_D_C)), T_W_D)
    assert np.allclose(pose_from_tq(pose_to_tq(T_W_C)), T_W_C)


def test_zarr_round_trip_preserves_arrays_and_attrs(tmp_path):
    rng = np.random.default_rng(0)
    tree = ArrayTree({"models/m1/points": rng.normal(size=(100, 3)).astype(np.float32),
                      "models/m1/offsets": np.arange(5, dtype=np.int64),
                      "models/m2/empty": np.zeros((0, 6), np.float32),
                      "scalar": np.array(2.5), "flags": np.array([True, False])},
                     attrs={"": {"models": ["m1", "m2"], "nested": {"a": [1, 2.5]}},
                            "models/m1": {"brand": "Osram", "power_w": 36.0}})
    write_zarr(tmp_path / "t.zarr", tree)
    back = read_zarr(tmp_path / "t.zarr")
    assert sorted(back) == sorted(tree)
    for k in tree:
        assert back[k].dtype == tree[k].dtype and back[k].shape == tree[k].shape and np.array_equal(back[k], tree[k])
    assert back.attrs[""] == tree.attrs[""] and back.attrs["models/m1"] == tree.attrs["models/m1"]
    assert list(back.groups("models")) == ["m1", "m2"]


def test_parquet_and_files_outputs_round_trip(tmp_path):
    df = pd.DataFrame({"a": [1, 2], "b": ["x", "y"], "c": [0.5, np.nan]})
    write_output(tmp_path, "t", "parquet", df)
    pd.testing.assert_frame_equal(read_output(tmp_path, "t", "parquet"), df)
    write_output(tmp_path, "r", "files", {"x/y.txt": b"hi", "z.bin": b"\x00"})
    assert read_output(tmp_path, "r", "files") == {"x/y.txt": b"hi", "z.bin": b"\x00"}
    with pytest.raises(ValueError, match="escapes"):
        write_output(tmp_path, "bad", "files", {"../evil": b""})


def test_zarr_group_append_and_lazy_read(tmp_path):
    """Frame groups appended one at a time read back per group, eagerly or lazily (an array
    is decoded only when read), equal to the tree written."""
    from lampflow.cache import LazyArrayTree

    rng = np.random.default_rng(1)
    frames = {f"frame_{i}": ArrayTree({"roi_0/dt3": rng.normal(size=(6, 5, 4)).astype(np.float16),
                                       "roi_0/segments": rng.normal(size=(3, 4)).astype(np.float32)},
                                      attrs={"roi_0": {"origin": [i, 2 * i]}}) for i in range(3)}
    path = tmp_path / "t.zarr"
    write_zarr(path, ArrayTree())
    for g, t in frames.items():
        write_zarr(path, t, group=g)
    assert read_zarr(path, "frame_9") == {}                      # absent group: empty
    for g, t in frames.items():
        eager, lazy = read_zarr(path, g), read_zarr(path, g, lazy=True)
        assert isinstance(lazy, LazyArrayTree) and list(lazy) == list(eager) == sorted(t)
        assert lazy.attrs["roi_0"] == eager.attrs["roi_0"] == t.attrs["roi_0"]
        assert len(lazy._arrays) == 2                             # nothing decoded yet
        assert np.array_equal(lazy["roi_0/dt3"], t["roi_0/dt3"]) and lazy["roi_0/dt3"].dtype == np.float16
        assert list(lazy._arrays) == ["roi_0/segments"]           # only what was read
        assert all(np.array_equal(a, eager[k]) for k, a in lazy.subtree("roi_0").items() for k in [f"roi_0/{k}"])

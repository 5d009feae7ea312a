"""Test-only per-frame stage: what a frame gets of the frame_poses source."""
import pandas as pd


def posed(frame, frame_poses, params):
    return {"pose": pd.DataFrame({"n_rows": [len(frame_poses)], "has_frame_id": ["frame_id" in frame_poses],
                                  "tx": [float(frame_poses.tx.iloc[0]) if len(frame_poses) else float("nan")]})}

# test-only pipeline: a per-frame stage reading the frame_poses source
# (tests/test_engine.py::test_per_frame_stage_gets_its_frame_pose_and_only_its_batch_poses_key_it)
sources:
  note: {field: note, loader: 'toy_stages:load_note', required: false}   # the tiny survey has it
stages:
  posed:
    function: toy_poses:posed
    granularity: per_frame
    inputs: {frame: source.frame, frame_poses: source.frame_poses}
    outputs: {pose: parquet}
    code: [toy_poses.py]

# test-only pipeline: a per-frame stage with large zarr outputs and a per-frame reader of
# them (tests/test_engine.py::test_per_frame_zarr_is_streamed_one_frame_at_a_time)
sources:
  note: {field: note, loader: 'toy_stages:load_note', required: false}   # the tiny survey has it
stages:
  ballast:
    function: toy_ballast:ballast
    granularity: per_frame
    inputs: {frame: source.frame}
    outputs: {arrays: zarr}
    params: {mb: 1.0}
    code: [toy_ballast.py]
  reader:
    function: toy_ballast:reader
    granularity: per_frame
    inputs: {frame: source.frame, arrays: ballast.arrays}
    outputs: {sums: parquet}
    code: [toy_ballast.py]

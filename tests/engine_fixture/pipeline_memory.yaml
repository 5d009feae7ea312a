# test-only pipeline: a per-frame stage with large zarr outputs and a per-frame reader of
# them (tests/test_engine.py: streamed zarr; drop_after_use per output)
sources:
  note: {field: note, loader: 'toy_stages:load_note', required: false}   # the tiny survey has it
stages:
  ballast:
    function: toy_ballast:ballast
    granularity: per_frame
    inputs: {frame: source.frame}
    outputs: {arrays: zarr, info: parquet}
    params: {mb: 1.0}
    code: [toy_ballast.py]
  reader:
    function: toy_ballast:reader
    granularity: per_frame
    inputs: {frame: source.frame, arrays: ballast.arrays}
    outputs: {sums: parquet}
    code: [toy_ballast.py]
  show:
    function: toy_ballast:show
    granularity: global
    volatile: true
    inputs: {info: ballast.info, sums: reader.sums}
    outputs: {report: files}
    publish: [report]
    code: [toy_ballast.py]

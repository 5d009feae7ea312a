# test-only pipeline (engine tests)
sources:
  note:
    field: note
    loader: toy_stages:load_note
    required: false
stages:
  brightness:
    function: toy_stages:brightness
    granularity: per_frame
    inputs: {frame: source.frame}
    outputs: {stats: parquet}
    params: {gain: 1.0, sleep_s: 0.0}
    code: [toy_stages.py]
  histogram:
    function: toy_hist:histogram
    granularity: per_frame
    inputs: {frame: source.frame, stats: brightness.stats}
    outputs: {hist: zarr}
    params: {bins: 16}
    code: [toy_hist.py]
  summary:
    function: toy_stages:summary
    granularity: global
    inputs: {stats: brightness.stats, frame_poses: source.frame_poses, note: source.note}
    outputs: {table: parquet, report: files}
    params: {label: "toy", sleep_s: 0.0}
    publish: [report]
    code: [toy_stages.py]
  timing:
    function: toy_stages:timing
    granularity: global
    volatile: true
    inputs: {records: source.run_records, table: summary.table}
    outputs: {report: files}
    publish: [report]
    code: [toy_stages.py]

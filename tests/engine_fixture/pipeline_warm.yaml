# test-only pipeline (engine tests): what a warm rerun imports. The source loader and the volatile
# page live in their own modules, so a test can tell whether a rerun ran them (sys.modules).
sources:
  note:
    field: note
    loader: toy_warm:load_note
    required: false
stages:
  brightness:
    function: toy_stages:brightness
    granularity: per_frame
    inputs: {frame: source.frame}
    outputs: {stats: parquet}
    params: {gain: 1.0, sleep_s: 0.0}
    code: [toy_stages.py]
  summary:
    function: toy_stages:summary
    granularity: global
    inputs: {stats: brightness.stats, frame_poses: source.frame_poses, note: source.note}
    outputs: {table: parquet, report: files}
    params: {label: "toy", sleep_s: 0.0}
    publish: [report]
    code: [toy_stages.py]
  timing:
    function: toy_warm:timing
    granularity: global
    volatile: true
    inputs: {records: source.run_records, table: summary.table}
    outputs: {report: files}
    publish: [report]
    code: [toy_warm.py]

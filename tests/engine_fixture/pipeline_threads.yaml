# test-only pipeline: a per-frame stage reporting the thread caps its worker process has
# (tests/test_engine.py: intra-task threads = cores // workers)
sources:
  note: {field: note, loader: 'toy_stages:load_note', required: false}   # the tiny survey has it
stages:
  threads:
    function: toy_threads:probe
    granularity: per_frame
    inputs: {frame: source.frame}
    outputs: {threads: parquet}
    params: {sleep_s: 0.0}
    code: [toy_threads.py]

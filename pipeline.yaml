# lampflow pipeline: the single place the DAG is declared (docs/CONTRACTS.md).
#
# sources: survey inputs beyond the engine's built-ins (frame, camera, extrinsic,
#   frame_poses, frame_index, frame_samples). `loader` is module:function(path) ->
#   (value, [files whose bytes enter the cache key]).
# stages: function (module:function), granularity (global | per_frame), inputs
#   (name: source.NAME | STAGE.OUTPUT), outputs (name: parquet | zarr | xml | files | json),
#   params (name: default; the paper's values unless measured otherwise), code (files,
#   relative to this file, whose content enters the cache key).

sources:
  catalogue:
    field: catalogue
    loader: lampflow.catalogue:load_catalogue
    required: true
  building:
    field: building
    loader: lampflow.gbxml:load_building_bytes
    required: false
  ground_truth:
    field: ground_truth
    loader: lampflow.evaluation:load_ground_truth
    required: false

stages:
  templates:
    function: lampflow.stages.templates:build_templates
    granularity: global
    inputs:
      catalogue: source.catalogue
    outputs:
      db: zarr
    params:
      min_elevation_deg: 10.0
    code: [stages/templates.py, lampflow/catalogue.py]

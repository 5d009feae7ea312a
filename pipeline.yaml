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
      min_elevation_deg: 10.0     # views from >= this elevation above the ceiling plane (paper: tilt [10, 90] deg)
      view_step_deg: 15.0         # mean angular spacing of viewpoints: 105 views; 10 deg doubles size+time for ~1 pp visibility (benchmarks/templates.py)
      sharp_threshold: 0.92       # paper's V: edge sharp when <na, nb> < V
      edge_step_m: 0.0015         # edge sampling step (paper: 1-2 mm)
      render_size_px: 1024        # square occlusion render; focal fits the largest model at nominal distance
      nominal_distance_m: 3.0     # camera distance of the occlusion render
      depth_tolerance_m: 0.003    # a sample is hidden when a surface is > this in front of it
      occlusion_window_px: 1      # half window of the depth test (3x3)
    code: [stages/templates.py, lampflow/catalogue.py, lampflow/meshedges.py, lampflow/templatedb.py, lampflow/render.py]

  candidates:
    function: lampflow.stages.candidates:detect_candidates
    granularity: per_frame
    inputs:
      frame: source.frame
      camera: source.camera
      catalogue: source.catalogue
      frame_poses: source.frame_poses   # this frame's T_W_D: world-tilt filter, gravity-constrained PnP (stages/candidates.py)
      extrinsic: source.extrinsic
    outputs:
      candidates: parquet
    params:
      box_kernel: 3             # paper: 3x3 normalized box filter
      hist_smooth: 11           # paper: 11-sample moving average of the normalized histogram
      b_upper: 1.0              # paper B_u (T_L: end of the dense background, see stages/candidates.py)
      b_lower: 0.015            # paper B_l (T_U: first rise of the histogram after T_L)
      require_peak: true        # a contour needs a saturated core (>= max(T_P, peak_min_level)) to get hypotheses (stages/candidates.py)
      peak_min_level: 230       # grey level floor of that core
      core_split: true          # T_U < peak_min_level: a failing blob that is mostly unsaturated is replaced by its cores' blobs (stages/candidates.py)
      core_split_max_fill: 0.5  # ... "mostly": saturated core pixels < this fraction of the blob
      opening_kernel: 3         # px, elliptic structuring element of the opening
      thin_max_width_px: 6.0    # px; saturated components this thin (minAreaRect) ...
      thin_min_aspect: 4.0      # ... and this elongated are kept whole by the opening (far grazing lamps); 0 width: off
      thin_outline_max_width_px: 10.0 # px; blobs this thin (minAreaRect) are outlined at the edge iso-level, not T_U; 0: off
      thin_outline_grow_px: 6.0       # ... unless that outline strays further than this from every T_U pixel
      thin_outline_min_aspect: 3.0    # ... and only bands at least this elongated (louvre cells, ~2:1, are not far lamps; stages/candidates.py)
      merge_distance_px: 6      # px, contours closer than this merge into one blob (convex hull)
      louvre_merge: true        # also merge the cells of a louvre (model_4) whatever their gap (stages/candidates.py: louvre_groups)
      louvre_gap_ratio: 2.0     # ... gap <= this x the cells' facing side
      louvre_align_min: 0.75    # ... facing sides overlap by >= this x the longer one (parallel, equal, collinear)
      louvre_max_depth_ratio: 1.5   # ... cell depth along the chain <= this x its facing side (lamps end to end are longer)
      louvre_max_gap_depth: 4.0     # ... gap <= this x the thicker one's thickness (parallel lamps side by side: >= 6.5)
      louvre_min_fill: 0.15     # ... the two fill >= this of their joint hull
      louvre_end_gap_tol: 0.25  # > 0: a chain's end sliver (last cell before the cut-off) at the chain's own blade gap (within this x it + 1 px) joins it, outline left out (stages/candidates.py: louvre_groups). r40 re-rendered route (/tmp/s7f, lampflow run): accepted false detections in model_4 openings 59 -> 26, precision 0.7625 -> 0.8571, fused lamps 20 -> 17 (matched 7, dup 1), no true sighting lost; benchmarks/candidates.py lab+office+demo recall, distractors, corner error, poses within 10 % unchanged
      louvre_border_clip: 0.3   # > 0: cells cut by the image border pair against the shorter facing side if both are this thin (thickness / longer facing side) and their free ends line up; joins a chain, never starts one. With end_gap_tol on r40: false in model_4 openings 26 -> 23, precision 0.8571 -> 0.8674, fused 17 -> 15, ids 223/228 -> 224/229; 0.5 without the free-end/seed rules merged lamps (recall 0.898 -> 0.806); benchmarks unchanged
      recessed_emitters: true   # fit a recessed emitter's (model_4 reflector, depth from the mesh) lit outline, not its opening ...
      recess_min_cells: 3       # ... on blobs merged from at least this many contours (louvre cells)
      recess_short_side: 0.6    # a louvre chain may stop this fraction of the lamp's length short of the recessed lit outline on its far short side (the thinnest cells near the blades' cut-off are lost; 0: off). r40 route (/tmp/s7a/r40, s7h): false detections in model_4 openings 23 -> 21 (0.7: 23, 0.8: 24), precision 0.8674 -> 0.8791, ids 224/229 -> 235/240, recall 0.8981 both, fused 15 both (model accuracy 0.857 -> 1.0), no true sighting lost; benchmarks demo s101-303 and lab+office s101 640x480 unchanged
      recess_short_max_reproj: 10.0   # ... tried on recessed poses whose two-sided fit misses max_reproj_px by at most this factor (the two-sided fit's own 10x gate); the stage 1.29x slower on 100 r40 frames (/tmp/s7h/timing.py)
      lip_emitters: false       # flush emitters (models 1-3): corners corrected for the bezel lip hiding the near rim (refine_lip_pose); off: with
                                # the 0.8 level demo own-model corner error 1.344 -> 1.666 px, lab+office 0.846 -> 1.100 (glare uncancelled); with level
                                # 1.0 0.545 px (demo 640x480) / 0.821 (lab+office 640x480) but lab+office poses within 10 % 0.71, and
                                # tests/test_selection.py's glare-free renders fail (stages/candidates.py)
      min_blob_area_px: 20.0    # px^2, smaller blobs get a row but no hypothesis
      border_margin_px: 1.5     # px; blobs whose polygon has a side along the image border get no hypothesis (with a pose: border_pnp); -1: off
      border_side_ratio: 0.5    # ... if that side is at least this fraction of the polygon's longest side
      border_complete_max_frac: 0.15  # a corner cut off by the border is completed (apex of its sides) if it adds <= this of the polygon; 0: off
      polygon_alt_ratio: 2.0    # a blob whose hypotheses all fail (reproj among them) tries Algorithm 1's last moves within this x the cheapest; 0: off
      border_pnp: true          # frames with a pose: border-cut polygons by the horizontal PnP letting the emitter run on out of view
      border_pnp_long_cuts: false     # ... also for polygons cut along a long side (else rejected, reason border: window panes, 2x slower)
      border_min_inside_frac: 0.5     # ... whose hypotheses need this fraction of the emitter inside the image
      subpixel_corners: true    # refine the Algorithm 1 corners: line fit to each side's sub-pixel iso-contour, intersect
      subpixel_level: 0.8       # iso-level between the local background (0) and T_U (1)
      subpixel_band_px: 1.5     # px around a side whose edge points it fits (at most 1/4 of the shortest side)
      subpixel_end_frac: 0.15   # fraction of each side's length at both ends left out (rounded corners)
      subpixel_max_shift_px: 3.0    # px; a corner moving further keeps its Algorithm 1 position
      subpixel_max_spread_px: 0.35  # px RMS; a ragged side (louvre cells) keeps its Algorithm 1 line
      roll_max_deg: 20.0        # paper: roll within +-20 deg (camera held upright)
      roll_free_cone_deg: 15.0  # no roll test when the emitter normal is this close to the optical axis
      tilt_min_deg: 10.0        # paper: tilt [10, 90] deg from the ceiling plane
      tilt_max_deg: 90.0
      world_tilt_max_deg: 10.0  # frames with a pose: emitter normal within this of world down (-z_W); -1: off
      gravity_pnp: true         # frames with a pose: also solve the emitter constrained horizontal (4 DOF) when no PnP pose passes
      distance_min_m: 0.3
      distance_max_m: 15.0
      max_reproj_px: 3.0        # RMS corner reprojection error of the PnP pose ...
      max_reproj_rel: 0.02      # ... or this fraction of the polygon's longest side, whichever is larger
      pnp_method: planar_lm     # both planar-ambiguity poses, LM-refined (paper: iterative; see stages/candidates.py)
    code: [stages/candidates.py, lampflow/polyfit.py, lampflow/catalogue.py, lampflow/transforms.py, lampflow/render.py]

  tensors:
    function: lampflow.stages.tensors:compute_tensors
    granularity: per_frame
    inputs:
      frame: source.frame
      camera: source.camera
      candidates: candidates.candidates
      templates: templates.db
    outputs:
      rois: parquet
      tensors: zarr
    params:
      n_bins: 60                # paper: 60 orientation bins over [0, pi) of the edge DIRECTION (lampflow/chamfer.py)
      truncate_px: 30.0         # px, per-bin DT truncation before the orientation recursion (FDCM, D2CO)
      penalty_px_per_bin: 0.5   # px per bin (FDCM d; D2CO lambda=6/rad = 0.314 px/bin at N=60); benchmarks/tensors.py --penalty
      dt_mask: precise          # exact Euclidean DT (FDCM); 5 = OpenCV 5x5 mask (D2CO)
      min_segment_px: 0.0       # px, LSD segments shorter than this are ignored
      roi_margin_px: 12         # px around the projected templates (>= selection.search_radius_px + refinement's drift + DT reach: stages/tensors.py).
                                # 16 -> 12 with the search off, lab s303 / demo re-run on cached candidates (/tmp/s5f/rerun.py): ids <=10 m/>=10 deg 263 -> 264/271,
                                # 270 -> 270/270; pose <=5 m 3.71 -> 3.70 cm, 2.11 -> 2.13 deg / 3.44 -> 3.46 cm, 0.99 -> 0.97 deg; ROI px 0.92/0.91x,
                                # tensors CPU 0.96/0.95x; refined templates stay >= 3.6 px inside the ROI. 8: lab 2.17 deg, templates leave the ROI
      view_neighbours: 4        # template views nearest the PnP line of sight that bound the ROI
      merge_rois: auto          # auto: merge overlapping ROIs when the union has no more pixels | never | always
      parallel_rois: 2          # threads over the ROIs of a frame (paper's PAR); at most the task's thread budget (cores // workers); results identical
      store_smooth: residual    # refinement's smoothed DT3: residual = int16 float32-minus-float16 bits of DT3, rebuilt bit-exact by tensors.roi_array;
                                # vs float32 (dt3_smooth stored), lab s303 / demo 30 frames (/tmp/s6d/ab.py): 2.75 -> 1.36 / 2.14 -> 1.03 MB/frame, write CPU
                                # 0.66x / 0.68x, stage+readers CPU 0.91x / 0.85x, same bits in; float16 = lossy. (DT3 is stored float16, IDT3 not at all: roi_tensors integrates)
      store_dt3: windows        # windows = only the per-bin DT windows (float32, ~6 % of N*h*w), DT3 / smoothed DT3 rebuilt by the readers with the stage's kernel, same bits;
                                # float16 = the float16 DT3 + store_smooth. Lab s303 120 frames, HEAD vs this, engine tasks re-run with 1 thread (/tmp/s8c/h/ab2.sh, 2+2 rounds,
                                # load 1.2-1.4): on disk 1.86 -> 0.08 MB/frame; CPU ms/frame tensors 71.0 -> 26.6, selection 32.5 -> 30.0, refinement 123.7 -> 101.6 (0.70x
                                # together, with that session's engine split and zarr fast paths); selection, detections, fusion and gbXML identical
    code: [stages/tensors.py, lampflow/chamfer.py, lampflow/templatedb.py]

  selection:
    function: lampflow.stages.selection:select_models
    granularity: per_frame
    inputs:
      camera: source.camera
      candidates: candidates.candidates
      templates: templates.db
      rois: tensors.rois
      tensors: tensors.tensors
    outputs:
      selection: parquet
    params:
      view_neighbours: 4        # template views nearest the PnP line of sight evaluated per hypothesis
      search_radius_px: 0       # px, image translations searched around each template pose (FDCM: 6; 0 = none: see pnp_prior)
      search_step_px: 2         # px, translation grid step (FDCM: 2)
      depth_search_frac: 0.1    # PnP distance searched within +-this fraction ...
      depth_search_steps: 0     # ... in this many steps each way (0: PnP distance only; was 2: see pnp_prior)
      backward_weight: 0.5      # cost = (1-w) FDCM + w image->template cost; 0 = FDCM only (measured: stages/selection.py)
      backward_region_px: 3.0   # px around the projected template whose image segments the backward cost charges
      pnp_prior: 0.03           # cost per px the emitter corners move off the PnP pose's image (0 = off). With the search on, FDCM moved starts
                                # from PnP's 3.7/9.0 cm to 14.2/15.2 cm (demo/lab median); 0.03 keeps PnP (99.5 %), = search off: demo ids
                                # <=10 m/>=10 deg 262/264 -> 270/270, pose <=5 m 3.48 -> 3.44 cm; lab 260/268 -> 263/271, 7.17 -> 3.71 cm; 0.64x time
      borrow_starts: twins      # none | twins (a model with the same emitter polygon as one with a hypothesis is started from that PnP pose) |
                                # all (+ the model's own PnP poses the candidates stage dropped: lab +1 id, demo -1, not adopted)
      borrow_views: 2           # views of a start from a dropped hypothesis (borrow_starts: all)
    code: [stages/selection.py, stages/tensors.py, lampflow/chamfer.py, lampflow/templatedb.py]

  refinement:
    function: lampflow.stages.refinement:refine_detections
    granularity: per_frame
    inputs:
      frame: source.frame
      camera: source.camera
      selection: selection.selection
      tensors: tensors.tensors
      rois: tensors.rois
      templates: templates.db
      catalogue: source.catalogue
      frame_poses: source.frame_poses   # this frame's T_W_D: level-mounting (gravity) prior on the lamp's world tilt
      extrinsic: source.extrinsic
    outputs:
      detections: parquet
    params:
      max_iterations: 100       # D2CO: 50-100 LM iterations (50: the rendered model_1 test case stops 3.5 cm off)
      huber_delta: 1.0          # px, f_scale of the robust loss (D2CO: huber 1.0)
      loss: huber               # D2CO's; arctan (f_scale 2) measured: same demo pose error, narrower basin (tests/test_refinement.py case 2 fails)
      score_threshold: 0.6      # accept a detection at phi >= this (D2CO ~0.6; ROC in benchmarks/refinement.py)
      coverage_threshold: 0.0   # ... and edge coverage F >= this (stages/refinement.py)
      grad_threshold: 0.02      # normalised gradient magnitude (intensity in [0,1] per px) a scored point needs
      offimage_score: 0.6       # score of a point projected outside the image (D2CO)
      runner_up_margin: 1.0     # refine every model whose FDCM cost is within this of the chosen one ([0,1] units): all
      refine_missing_models: true   # also refine catalogue models FDCM had no hypothesis for (depth scaled by emitter size)
      border_cut_px: 5.0        # px; a blob whose chosen emitter reaches this near the image border across one end is cut by it: a model running out of view is not early-rejected
                                # (continue_cut_models) and a missing model starts with the end in view kept (missing_model_start); -1: off (stages/refinement.py). With identify_in_image,
                                # /tmp/s7b/h/run.py (candidates -> refinement, every frame), ids <= 10 m / >= 10 deg: lab s303 330/340 -> 334/341, lab s404 237/243 -> 240/244, demo
                                # 278/278 same; poses of sightings right in both bit-identical. 2 px (and no corner/inside gates): lab 342/349 but demo 278 -> 277 (a model_2 74 % in view -> model_1)
      border_min_inside_frac: 0.3   # ... that start only when >= this of its emitter area is then in the image (0.48 for lab frame 86's lamp, 51 % in view; 0.05 demo frames 26-27), else the area-ratio start
      identify_in_image: true   # identification phi over a model's in-image points (phi scores off-image points offimage_score; acceptance keeps phi): lab frame 81 from the GT pose model_1 0.749 -> 0.874
      identify_in_image_min: 0.4    # ... for a model with at least this fraction of its points in the image
      identify_level_sigma_deg: 0.2 # deg; >0: a larger-emitter rival within identify_level_ratio of the winner whose pose is nearer level by identify_level_tilt_margin_deg is compared with it refined level at this
                                # sigma (stages/refinement.py identify_level: a shorter model traces a far grazing lamp by tilting 5-10 deg); 0 = off. /tmp/s7b/h/run.py, ids <= 10 m / >= 10 deg, off -> on:
                                # lab s303 600 frames (every 5th) 521/532 -> 528/532, all accepted on a lamp 566 -> 586/607; lab s303 120 fr 338/340 -> 339/340 (81 L003, cut by the border);
                                # lab s404 243/244, demo 278/278: no detection changed; poses of unchanged ids bit-identical
      identify_level_ratio: 0.7     # ... rivals with an identification score >= this x the winner's
      identify_level_tilt_margin_deg: 0.5   # ... whose D2CO pose is at least this nearer level (world tilt) than the winner's. 0: the same on all four surveys; 1.5: 600 fr 527/532, lab 338/340
      identify_level_larger_only: true  # ... and whose emitter is larger. false (margin 1.5): 600 fr 526/531, lab 120 fr 338/340 -> 337/339 (119 L025, a lamp tilted 2 deg, -> model_2); every model_1 -> model_2 switch in those runs was wrong
      identify_level_iterations: 30 # ... iterations of those level fits
      prune_after_iterations: 0 # >0: all models get this many iterations, only the best prune_keep the rest. Demo, 150 frames, 296 eligible sightings (compiled LM): 0/10/20/30 -> 248/242/244/242 correct ids at 1/0.89/0.76/0.82x CPU per frame: not adopted
      prune_keep: 2
      identify_by: phi_f        # the blob's model maximises phi * coverage F (phi | f | phi_f | phi_r)
      coverage_radius_px: 2.0   # px, an edge within this (similar direction) explains a point / is explained
      coverage_bins: 8          # orientation bins over [0, pi) of the coverage match (same or adjacent bin)
      edge_low: 0.02            # Canny hysteresis thresholds of the coverage edges, normalised gradient units
      edge_high: 0.05
      exclude_suspension: true  # template points beyond the body height (wires, canopy) are not used
      exclude_behind_emitter: true  # template points seen through the lit emitter polygon are not used
      reselect_every: 10        # iterations between template-view re-selections
      stop_motion_px: 0.02      # px: a round (reselect_every evaluations) moving no template point further ends the fit as converged (lampflow.d2co.refine_pose); 0 = scipy's tolerances only (they fired in 5 % of rounds). Lab s303 / demo, same cached inputs: ids and pose medians kept, iterations per model median 100 -> 30, refinement CPU 0.82 -> 0.75x of HEAD (/tmp/s5c/timing2.py); 0.05: lab pose median 7.17 -> 7.29 cm
      early_reject_ratio: 4.0   # after early_reject_rounds rounds a model whose cost per point is over this x the blob's lowest is not refined further, scored or identified (fit: "rejected"); 0 = off. Measured after 1 round: identified / true model up to 3.74 / 3.06x (lab s303), 2.29 / 2.40x (demo); 4.0 drops 25 % of the models, same ids, 0.75 -> 0.65x CPU. roi_margin_px 12 inputs (/tmp/s6e/ab.py): up to 1.85 / 2.75x (lab), 2.71 / 2.21x (demo); 3.0: LM evaluations -13 % / -10 %, but demo ids 281 -> 280/285: kept 4.0
      early_reject_rounds: 1
      max_points: 300           # template points per optimisation round (evenly strided). 200 (with stop_motion_px 0.02, early_reject_ratio 4): lab s303 ids 260/268 -> 262/270, demo in range 263/264 both, all elevations 273 -> 271/277, ~0.9x CPU, but the rendered model_4 test case (tests/test_refinement.py) is then identified as model_1: kept. 250 (roi_margin_px 12 inputs, /tmp/s6e/ab.py): CPU 0.88x (lab) / 0.93x (demo), correct ids same (267, 281) but one or two more accepted wrong ones, demo pose median 3.51 -> 3.57 cm: kept
      min_depth_m: 0.1          # cheirality bound on t_z
      tensor: dt3_smooth        # ROI array the residual reads (dt3_smooth | dt3)
      optimizer: lm             # compiled trust-region LM (lampflow.d2co._lm_round) | scipy (least_squares trf, the reference: same minima, tests/test_d2co.py)
      polish: winner            # sub-pixel polish of the identified model's pose on the ROI's LSD segments (lampflow.d2co.polish_pose) | all | none. Demo 150 fr: pose <=5 m median 9.08 -> 3.74 cm; lab s303: 8.82 -> 7.60 cm (rotation 4.6 -> 5.9 deg); ids unchanged (stages/refinement.py)
      polish_max_dist_px: 1.5   # px gate of a point -> segment-line association (3, 4: worse on both surveys). With polish_lip, 2 -> 1.5 (/tmp/s6c/h/replay.py, pose <=5 m):
                                # lab s303 3.54 -> 3.04 cm, 1.68 -> 1.71 deg; demo 3.51 -> 3.35 cm, 0.86 -> 0.88 deg; lab s505 3.29 -> 3.28 cm, 0.93 -> 0.87 deg; 1.0: lab 3.08 cm 1.41 deg, demo 3.45 cm
      polish_lip: true          # the bezel lip's inner bottom edge is the lit outline on the sides the camera is beyond (saturation shoulder), no target on the others
                                # (RimMask.classify); false: matched to segments = the emitter's glare edge, -0.7 px (lab s303 model_1 at GT poses, /tmp/s6c/h/diag.py).
                                # With polish_max_dist_px 1.5 vs false/2.0: lab s303 3.63 -> 3.04 cm, 2.13 -> 1.71 deg; demo 3.38 -> 3.35 cm, 0.98 -> 0.88 deg; lab s505 4.44 -> 3.28 cm, 1.13 -> 0.87 deg
      polish_angle_tol_deg: 10.0    # direction tolerance of that association
      polish_huber_px: 0.5      # px, Huber delta of the polish's point-to-line residuals
      polish_rounds: 4          # association rounds (stop early when they repeat)
      polish_max_step_px: 4.0   # px; a polish moving any point further is discarded (local correction only)
      polish_max_phi_loss: 0.0  # the polished pose is kept only when its phi is not lower than this below D2CO's (1.0 = always: lab lost 1 correct id)
      polish_shoulder: true     # emitter-outline points use the saturation shoulder of the image profile, not LSD's glare edge (d2co.saturation_shoulder)
      polish_shoulder_drop: 6.0 # grey levels below the plateau that mark the shoulder (3, 12: worse)
      polish_shoulder_offset_sigma_px: 0.0  # px; >0: the polish fits one outward offset of the shoulder targets with the pose (prior sigma this; lampflow.d2co.polish_pose): the shoulder sits a lamp-dependent
                                # -0.44 .. +0.43 px off the outline at GT poses (emitter brightness at its rim; lab s303 f600 /tmp/s8b/h/shoulder.py), read as a per-lamp depth bias. 0.5 vs 0 (/tmp/s7b/h/run.py, ids unchanged everywhere):
                                # lab s303 f600 (STEP 5) pose <=5 m 5.13 -> 4.06 cm, 1.37 -> 1.45 deg; lab s404 6.04 -> 5.93 cm, 1.65 -> 1.57; but lab s303 f120 3.11 -> 3.70 cm, 1.22 -> 1.36; demo 3.35 -> 3.43 cm, 0.91 both
                                # (the housing segments, then alone in setting the scale, have their own bias); 0.15: f600 4.37 cm / 1.39, f120 3.41 / 1.23: off
      polish_glare_level: 240.0 # segments whose brighter side (1.5 px off) is >= this are glare edges, not matched; 0: off
      polish_lsd_offset_px: 0.125   # added to LSD coordinates (OpenCV LSD at scale 0.8: -0.125 px, lampflow/chamfer.py)
      tilt_sigma_deg: 0.5       # deg, sigma of the level-mounting prior in D2CO (lamp z axis vs world up, via the frame pose; 0 = off; no pose: off)
      polish_tilt_sigma_deg: 0.5    # deg, the same prior in the polish. Same cached inputs (/tmp/s4e/rerun.py), sigma 0 -> 0.5: demo pose <=5 m 3.74 -> 3.48 cm, 1.47 -> 0.99 deg; lab s303 7.60 -> 6.87 cm, 5.92 -> 2.08 deg, ids 240/263 -> 251/267; 0.25/0.1: lab better, demo loses 10/39 matched sightings (L004 -> model_3)
      emitter_iou_power: 2.0    # identification score x (IoU of the projected emitter with the blob's saturated region)^this; 0 = off (stages/refinement.py emitter_overlap). With sigma 0.5: 0 -> 2 demo ids 270/277 -> 272/277 (<=10 m, >=10 deg 260/264 -> 262/264), lab 251/267 -> 260/268; 1: lab 257/268
      emitter_level: 230.0      # grey level of that saturated region
      emitter_min_iou: 0.3      # no emitter term when no model's IoU reaches this (the lit region is not one emitter); surveys: best IoU >= 0.75 always
      emitter_region: visible   # polygon: the opening for every model (twins equal) | visible: the IoU x the agreement of the model's lit share of its opening (its own frame/louvres, catalogue mesh) with the saturated share. visible vs polygon, ids <=10 m/>=10 deg (/tmp/s7a/rerun.py = s6b's harness, live code, s7a): lab s303 264 -> 267/271, lab s404 237 -> 240/243, lab s505 328 -> 331/331, demo 270/270 both; the 20k demo route's 500 stride-40 frames re-rendered with the current synth (/tmp/s7a/r40, lampflow run) 222/228 both. On that route's old frames (/tmp/long/demo20k, rendered before the synth recessed model_4's reflector behind its louvres: lit flush over them, ground truth 0.99 visible at 11 deg) 252/324 -> 225/309, model_4 30/97 -> 3/82: their model_4 is not the catalogue's. Predicted lit share vs ground truth, model_4 in frame: median |diff| 0.000 (n 66; 0.018 on the 13 lit) on the re-render, 0.99 on the old frames; refinement ms 1.05-1.07x polygon (s7g, /tmp/s7g/harness2.sh, load 1.5-2.7; 1.07-1.09x before s7g's cheaper term)
      emitter_in_image: true    # the emitter IoU's union counts only the in-frame part of the projected polygon (a lamp cut by the frame border is lit only up to it). false -> true with visible: lab s404 238 -> 239/241 (104 L003 model_2 -> model_1), lab s303 and demo the same ids
      emitter_share_tol: 0.1    # tolerance of that agreement (glare fills a flush diffuser's bezel strip at grazing views); 0: demo 268/270 (L004 model_2 at 10 deg -> model_1); 0.05: the same ids as 0.1 on all three surveys
      max_depth_change: 0.0     # >0: a model whose refined |t| left its start's by more than this fraction scores phi 0. 0.25: ids within 10 m/>=10 deg demo 257/260 -> 259/260, lab s303 240/263 -> 244/266, but demo all-elevation 264/274 -> 261/274 (model_1 at 9.7 deg, whose area-scaled start is wrong, rejected): off
    code: [stages/refinement.py, lampflow/d2co.py, lampflow/templatedb.py, lampflow/transforms.py]

  fusion:
    function: lampflow.stages.fusion:fuse_detections
    granularity: global
    inputs:
      detections: refinement.detections
      frame_poses: source.frame_poses
      extrinsic: source.extrinsic
      catalogue: source.catalogue
      camera: source.camera
    outputs:
      lamps: parquet
      associations: parquet
    params:
      association_distance_m: 0.4   # paper §3.5 threshold: join the nearest lamp closer than this
      ray_weight: 0.5               # along-viewing-ray share of that distance (PnP errs in depth)
      min_score: 0.0                # on top of refinement's `accepted`
      min_detections: 2             # lamps seen fewer times are dropped (lamp_id -1 in associations)
      merge_reprojection_px: 20.0   # merge pass: median reprojection gap between two tracks
    code: [stages/fusion.py, lampflow/transforms.py]

  bim:
    function: lampflow.stages.bim:write_bim
    granularity: global
    inputs:
      lamps: fusion.lamps
      building: source.building
      catalogue: source.catalogue
    outputs:
      gbxml: xml
      assignments: parquet
    params:
      space_tolerance_m: 0.3        # lamps this far outside every Space boundary go to the nearest (shell-to-wall gap)
      geometry: shell               # Space boundary: shell (ShellGeometry, else Surfaces) | surfaces
    code: [stages/bim.py, lampflow/gbxml.py, lampflow/transforms.py]

  reports:
    function: lampflow.stages.reports:build_reports
    granularity: global
    inputs:
      detections: refinement.detections
      candidates: candidates.candidates
      rois: tensors.rois
      lamps: fusion.lamps
      associations: fusion.associations
      assignments: bim.assignments
      gbxml: bim.gbxml
      catalogue: source.catalogue
      ground_truth: source.ground_truth
      frame_index: source.frame_index
      frame_samples: source.frame_samples
      camera: source.camera
      frame_poses: source.frame_poses
      extrinsic: source.extrinsic
      building: source.building
      templates: templates.db
    outputs:
      report: files
    publish: [report]
    params:
      match_iou: 0.5                # a detection is on a true lamp when their image emitters overlap by this IoU
      min_visible_fraction: 0.9     # a lamp sighting must be found (else "missed") when this visible ...
      max_distance_m: 10.0          # ... at most this far (paper: ~10 m) ...
      min_elevation_deg: 10.0       # ... and this high above the ceiling plane (paper tilt filter)
      lamp_match_distance_m: 0.5    # a fused lamp matches a true lamp within this distance (paper 0.4 m association)
      distance_bins_m: [0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 15.0]
      angle_bins_deg: [0.0, 10.0, 20.0, 30.0, 45.0, 60.0, 90.0]
      confidence_score: 0.85        # paper: every misclassification scored below 0.85
      dpi: 100
    code: [stages/reports.py, lampflow/evaluation.py, lampflow/gbxml.py, stages/tensors.py, lampflow/templatedb.py]

  tensor_comparison:
    function: lampflow.stages.reports:tensor_comparison
    granularity: global
    inputs:
      rois: tensors.rois
      frame_samples: source.frame_samples
    outputs:
      comparison: json
    params:
      n_bins: 60                    # keep equal to tensors' params: the whole-image tensors timed here
      truncate_px: 30.0
      penalty_px_per_bin: 0.5
      dt_mask: precise
      min_segment_px: 0.0
      whole_image_frames: 6         # sample frames on which the whole-image tensors are timed
      parallel_rois: 2              # threads of the PAR column (tensors' parallel_rois)
    code: [stages/reports.py, stages/tensors.py, lampflow/chamfer.py]

  timing:
    function: lampflow.stages.reports:timing
    granularity: global
    volatile: true                  # never cached: rendered from the cache's records at every publish
    inputs:
      records: source.run_records
      comparison: tensor_comparison.comparison   # timed once, cached: a warm rerun does not re-time tensors
      camera: source.camera
    outputs:
      timing: files
    publish: [timing]
    params:
      dpi: 100
    code: [stages/reports.py]

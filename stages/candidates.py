"""Stage ``candidates``: per-frame pose candidates from bright blobs (paper §3.2).

Pipeline for one greyscale frame (paper §3.2.1–3.2.3):

1. 3×3 normalized box filter (``box_kernel``).
2. Normalized histogram ``F[k] = f[k]·256/(m·n)`` of the smoothed image (mean
   bin value 1), smoothed by an 11-sample centred moving average (``hist_smooth``;
   bins outside 0…255 count as empty) → ``F̂``.
3. Thresholds ``T_L`` (``b_upper`` = B_u = 1) and ``T_U`` (``b_lower`` = B_l = 0.015),
   see :func:`histogram_thresholds` for how the paper's formula is read; the
   binary image is ``smoothed ≥ T_U``. Also ``T_P`` (:func:`peak_threshold`), the
   foot of the histogram's rise into the saturation peak (region iii).
4. Morphological opening (``opening_kernel`` px: elliptic when odd, square when
   even; 1 = none), external contours
   (Suzuki–Abe, ``cv2.findContours``), contours whose gap is ≤ ``merge_distance_px``
   merged into one blob by the convex hull of their union (a lamp's tubes
   separated by a dark bar become one blob). Not in the paper
   (``require_peak``, default on): a contour without a pixel ≥ ``T_P`` — no
   saturated core, so not a light source (the paper's region iii is "centres of
   light sources") — is merged only with other such contours and its blob gets
   no hypothesis (reason ``no_peak``). Why: the paper's ``T_U`` is the *first*
   rise of the histogram after ``T_L``; a lit housing side at grey ≈ 160–200
   makes a bump of region (ii) there (tests/test_selection.py, model_1 at
   VIEWS[2]: ``T_U = 158``), the side's contour lies within the merge distance
   of the emitter's, the hull of both is not the emitter and no hypothesis
   passed (reprojection 3.5 px). Thresholding at ``T_P`` instead (the foot of
   the saturation peak, 244 there) fixes that but splits a louvred emitter
   (model_4) into cells whose hull is ~20 % smaller than the emitter; the
   saturated-core test keeps the paper's ``T_U`` outline for both (recall on
   synthetic surveys unchanged, figures in the closing note of issue 5). The core
   must also reach ``peak_min_level`` (230 of the box-filtered frame): in a frame
   with no lamp in view nothing saturates, ``T_P = T_U`` and dull ceiling patches
   became blobs with kept hypotheses. Measured with benchmarks/candidates.py
   (seeds 101/202): every eligible lamp of lab/demo reaches ≥ 247; demo (150
   frames, 640×480 + 800×600) distractors rejected 0.930 → 1.000 of 229, recall
   unchanged (0.950); lab recall unchanged (0.894, 977 lamp-frames); office
   640×480 recall unchanged (0.950) with and without the level.
   The paper opens the binary image (kernel size not stated); the default is a
   3×3 ellipse (a cross). It costs recall: at ``T_U`` (≈ 242 on saturated frames)
   a far lamp seen at 10–16° elevation is a diagonal band 1–3 px wide, which the
   cross erases or cuts at its acute ends. Measured with benchmarks/candidates.py,
   640×480, lab seed 202 (407 eligible lamp-frames) / office seed 101 (119) /
   demo seed 202 (97, 150 frames): recall 0.801 / 0.916 / 0.948 with the 3×3
   opening, 0.907 / 0.916 / 0.948 with a 2×2 one, 0.956 / 0.950 / 0.948
   without; distractor blobs rejected 24/24, 0.895 of 503, 73/73 with 3×3 and
   25/25, 0.899 of 535, 133/133 without (the extra specks are < 20 px² and get
   reason ``area``); median corner error of eligible unoccluded lamps 1.03 →
   1.00 px (lab). ``opening_kernel: 1`` is the better setting on these figures;
   it is not the default because the downstream selection test of model_2 at
   tests/test_selection.py VIEWS[2] then fails (its coarse pose moves from
   < 8 % to 12 % of the distance while the candidate's corners move < 0.07 px).
   Instead the 3×3 opening is kept and the components of the un-opened mask that
   are thin (``cv2.minAreaRect`` width ≤ ``thin_max_width_px``), elongated
   (length ≥ ``thin_min_aspect`` × width), saturated (a pixel of the peak mask)
   and damaged by the opening are restored whole
   (:func:`thin_saturated_components`). Specks, stubs and unsaturated rims are
   still opened away. Measured with benchmarks/candidates.py, 640×480, lab + office
   seeds 101/202 (751 eligible lamp-frames): width 4 px, recall 0.872 → 0.915
   (lab seed 202: 0.801 → 0.880), distractors rejected 0.867 → 0.864 of 797; with
   the sub-pixel corners and the world filters below, 4 → 6 px moved lab seed 202
   from 0.860 to 0.931 (a far lamp's band is a thin parallelogram whose acute ends
   the opening cut, shortening the polygon and failing its PnP).
   Not in the paper (``louvre_merge``, default on): the cells of a louvred
   luminaire (model_4: 15 transverse blades 2 mm thick, 40 mm deep, 77 mm pitch, in
   front of the lit reflector) are merged into one blob whatever their gap
   (:func:`louvre_groups`: neighbouring contours whose facing sides are parallel, of
   equal length and aligned, whose gap is short against those sides and against the
   thicker one's thickness, that fill enough of their joint hull and are not
   elongated along the chain). Why: the gap between cells is a blade's shadow,
   ``40 mm · tan`` of the viewing angle along the lamp, so it grows with the cell
   size and cannot be a fixed distance. Measured on frames of the demo scene's
   model_4 lamps rendered by lampflow.synth (set A: 40 views from 25–85° elevation,
   1–2.4 m; set B: 40 from 14–45°, 1.2–3.7 m; lamp-frames ≥ 90 % visible, scripts in
   the closing note of issue 5): nearest-neighbour gaps of 3–12 px (4 frames of A)
   against ``merge_distance_px`` 6; in a rendered view of tests/test_candidates.py
   (≈ 35°) cells 6–16 px deep with gaps of 8–10 px, up to 1.36 × the cell's facing
   side (so ``louvre_gap_ratio`` 2). Blobs of ≥ ``min_blob_area_px`` per lamp-frame
   8.38 → 1.19 (A, 16 lamp-frames) and 6.22 → 0.94 (B, 32; below ≈ 25° along the lamp
   the blades hide the reflector, a louvre's cut-off, and the lamp gives none); one
   blob in all: 0 → 9 of 16 (A), 0 → 10 of 32 (B); the others keep some cells or
   specks apart, mostly < 20 px² (no hypothesis). A larger merge
   distance was not used: it does not scale with the cells and merges far lamps of a
   row; nor a closing along the blob's axis (its kernel would have to be as long as the
   largest gap, ~12 px at 1.4 m, bridging two lamps a few px apart). The guards
   against merging two lamps: parallel lamps side by side are separated by many times
   their width (``louvre_max_gap_depth``), lamps end to end are long along the chain
   (``louvre_max_depth_ratio``). An unsaturated contour joins a chain only through a
   saturated chain member, so the saturated-core rule above still keeps a lit housing
   side out of the lamp's blob. Near the cut-off (issue 5/7, the 20k demo route
   re-rendered, /tmp/s7a/r40) two kinds of cells escaped the chain and were each fitted as
   a lamp 10–16 m away: the last sliver before the frame wall (its pair fails the fill
   test or, thresholded in part, the alignment; ``louvre_end_gap_tol``: it joins at the
   chain's own blade gap, outline left out) and cells cut short by the image border
   (``louvre_border_clip``). Accepted false detections inside model_4 openings 59 → 23,
   precision 0.7625 → 0.8674, fused lamps 20 → 15, no true sighting lost (s7f's note).
   Not in the paper (``thin_outline_max_width_px``, default 10 px; 0 disables): a blob
   whose minimum-area rectangle is at most that wide gets as its outline the closed
   iso-contours of the box-filtered frame at the emitter-edge level that the sub-pixel
   refinement uses (``bg + subpixel_level·(T_U − bg)``, step 5), not its ``T_U``
   pixels (:func:`thin_blob_outlines`), and its area is theirs. Why: a far lamp at
   grazing elevation is a band 2–5 px wide whose blurred profile barely reaches
   saturation, so above ``T_U`` only its crest remains, 1–2 px wide and often broken;
   its contour area fell under ``min_blob_area_px`` (reason ``area``) or its hull was
   not the emitter, the PnP ill-posed and the world-tilt filter rejected it. Guards:
   contours that stay open (the crop grows to 64 px around the blob) or stray more
   than ``thin_outline_grow_px`` from every ``T_U`` pixel (the level joins a lit
   housing side or a wall) leave the blob as it was; other blobs wholly inside the
   contours (pieces of the same crest) join it; only a band at least
   ``thin_outline_min_aspect`` (3) times longer than wide is one: a louvre cell (≈ 2:1,
   demo frame 0) outlined so became a "lamp" 12–15 m away (demo: 7 false fused lamps,
   per-frame precision 0.88; with the guard 0 false, 0.97, lab + office recall unchanged
   at 0.9887). Measured with benchmarks/candidates.py,
   lab + office, seeds 101/202, 640×480 + 800×600 (1498 eligible lamp-frames): recall
   0.948 → 0.972 with 6 px, distractors rejected 0.995 → 0.996 of 1311, pooled median
   corner error of eligible unoccluded lamps 0.882 → 0.849 px (lab seed 202 640×480
   alone: recall 0.924 → 0.985). With all of steps 5–7 below (long cuts on), 6 → 10 px:
   recall 0.983 → 0.991, distractors 0.996 → 0.996, corner error 0.849 → 0.829 px, demo
   unchanged (0.996): the acute ends of a band 6–10 px wide fade under ``T_U`` too, so Algorithm 1
   cut them square and the PnP of the shortened polygon was off (lab seed 202, 800×600,
   frame 32, model_1 at 6.5 m, 15.7°: 9.3 m and 20° world tilt → 6.40 m, 1.4°).
   Not in the paper (``core_split``, default on; ``core_split_max_fill`` 0.5): when the
   frame's ``T_U`` lies below ``peak_min_level`` — the first rise after ``T_L`` is a bump
   of lit surfaces (lit ceiling panels, a white wall), not the saturation peak — a
   saturated blob whose core pixels (≥ max(``T_P``, ``peak_min_level``)) cover less than
   half of it is the lamp plus its lit surroundings. If that blob gets no kept hypothesis,
   the blobs found by the same steps (opening, contours, merge, louvre cells) on its core
   pixels alone replace it (:func:`split_by_cores`; their sub-pixel refinement, step 5,
   uses the core level instead of ``T_U``). The paper's thresholds stay the histogram's;
   the core level is the one every blob must reach anyway. Why: demo seed 303, frames
   87–95, model_2 L004 at 2.6 m: ``T_U`` = 147, the lamp's blob was the whole lit panel
   around it (9440 px², reprojection ≥ 5.7 px for every model), 17 eligible lamp-frames
   missed. Only when the blob fails: a louvred model_4 is mostly unsaturated too (lit
   reflector between the blades; tests/test_candidates.py, two model_4 side by side,
   ``T_U`` = 161) but its ``T_U`` outline is its opening and fits (corner error 0.47 px;
   split unconditionally, its cells became 6 blobs and 44 px). Measured with
   benchmarks/candidates.py, demo seed 303, 150 frames, 640×480 + 800×600 (434 eligible
   lamp-frames): recall 0.908 → 0.947 (the 17 L004 lamp-frames; the same split
   unconditionally), distractors 108 of 108 rejected before and after. Lab + office, seeds
   101/202, 640×480 + 800×600 (1498), with ``polygon_alt_ratio`` below: recall 0.9887 →
   0.9900, distractors rejected 1305 → 1305 of 1311, pooled median corner error of eligible
   unoccluded lamps 0.828 → 0.828 px (n = 1378).
5. Algorithm 1 (:func:`lampflow.polyfit.fit_polygon`, combined inner/outer
   scores) with ``k`` = number of emitter corners of each catalogue model.
   Not in the paper (``border_complete_max_frac``, default 0.15; 0 disables): hull
   edges along the image border are cuts, not emitter sides; Algorithm 1 first reduces
   the hull to ``k`` + (number of cuts) vertices, then each cut is replaced by the apex
   of its neighbouring sides (the outer generator) when they converge beyond it and the
   triangle added is at most that fraction of the polygon (a lamp ≥ 90 % visible misses
   ≤ 11 % of its visible area) — a corner the border cut off. Demo seeds 101/202, 150
   frames, 640×480 + 800×600 (482 eligible lamp-frames), with the thin outline: recall
   0.950 → 0.971, distractors 229 of 229 rejected before and after.
   Not in the paper (``polygon_alt_ratio``, default 2.0; 0 disables): a blob (not cut by
   the border) none of whose hypotheses is kept, some failing on reprojection, gets the
   other polygons of Algorithm 1's last step whose score is within that factor of the
   cheapest (:func:`lampflow.polyfit.polygon_alternatives`); of those giving a kept
   hypothesis, the one whose best kept hypothesis has the smallest reprojection error
   replaces the blob's rows. Why: when a corner of the emitter is missing from the blob
   (hidden by a lamp in front, or dark), the hull is the emitter with that corner cut, and
   Algorithm 1's cheapest move can make a spike of a neighbouring corner while the move
   restoring the hidden one costs nearly as much: demo seed 303, frame 15, model_3 L008 at
   4 m: scores 56.8 (chosen, reprojection 5.4 px) and 58.8 (0.06 px); frame 10: 54.7
   (7.0 px) and 88.4 (0.09 px), hence the factor 2. The PnP decides, as it does between
   correspondences. Demo seed 303 (434): recall 0.947 → 0.965 (8 of the 9 L008
   lamp-frames), distractors 108 of 108 rejected.
   Not in the paper (``subpixel_corners``, default on): the polygon's corners are
   refined to sub-pixel (:func:`refine_corners`): each side gets a line fitted
   (``cv2.fitLine``, Huber) to the points of the blob's iso-contour
   (:func:`iso_edge_points`, marching squares by ``contourpy``) that lie within
   ``subpixel_band_px`` of it, away from its ends (``subpixel_end_frac``) and whose
   gradient faces the side; neighbouring lines are intersected
   (:func:`lampflow.polyfit.refine_polygon_sides`). Why: Algorithm 1's corners are
   hull vertices of pixel-quantised outline points, cut off by the blob's blurred
   (rounded) corners. The iso-level is ``bg + subpixel_level·(T_U − bg)``, ``bg``
   the median of the crop's pixels below ``T_U``: at ``T_U`` itself (level 1) the
   outline lies ~0.6 px inside the emitter (the threshold is near saturation) and
   the pooled median corner error of eligible unoccluded lamps (lab + office,
   640×480, seeds 101/202) went 1.098 → 1.256 px; level 0.75 → 1.041, 0.85 → 0.857,
   0.8 → 0.817 px (recall 0.915 → 0.939). 0.8, not 0.85 (0.741 px with the world
   filters), because at 0.85 tests/test_selection.py model_2 at VIEWS[2] fails:
   the candidate's pose improves (6.8 → 6.4 % of the distance) but the selection's
   coarse depth moves to 1.05 (11.7 %). A side whose points scatter by more than
   ``subpixel_max_spread_px`` RMS keeps its Algorithm 1 line: the ends of a
   louvre's cells (model_4) make a ragged edge whose outer envelope (the hull) is
   the better estimate (rendered model_4, tests/test_selection.py VIEWS[1]: corner
   error 1.25 px without refinement, 2.09 refined without this test, 1.37 with it).
6. PnP of the model's emitter corners against the fitted polygon, one
   hypothesis per corner correspondence that the emitter's symmetry does not
   make redundant. The paper's solver is ``SOLVEPNP_ITERATIVE`` (Levenberg–
   Marquardt; ``pnp_method: iterative``); the default ``planar_lm`` refines *both*
   solutions of the planar ambiguity with the same LM and keeps the one that
   passes the filters (see :func:`solve_emitter_poses` for the measurement).
   Not in the paper (``recessed_emitters``, default on): for a model whose lit
   surface lies behind its opening (:func:`emitter_recess_m`, from the catalogue mesh:
   model_4's reflector 40 mm up the cavity, 0 for the diffusers of models 1–3), the
   merged blob is the lit outline seen through the opening, not the opening: along
   each side it is the opening's edge when the camera is outside that side and the
   reflector's edge when inside (:func:`recessed_outline_px`). Each PnP pose is
   refined so that this outline fits the polygon (:func:`refine_recessed_pose`,
   6-DOF LM), and the row's ``corners_px`` are the opening projected by that pose.
   Only on blobs merged from ≥ ``recess_min_cells`` contours (a louvre chain; a
   single contour is a flush emitter, or a louvre too far away to split, and is fitted
   as the opening as before): on every model_4 hypothesis the fit made lab frames ~6×
   slower (5 frames of lab seed 202, one process, load ≈ 7: 424 → 2599 ms/frame); with
   the gate 99 / 98 / 96 ms/frame without louvre merge / merge only / both (load ≈ 4).
   Measured on the rendered model_4 frames above (sets A / B): median corner error
   of the kept model_4 hypotheses to the projected opening, fitting the cells' hull
   as the opening → fitting the lit outline, 11.74 → 2.45 px (A; kept on 12 → 11 of
   16 lamp-frames, within max(3 px, 3 % of the lamp's length) on 6 → 7) and
   22.30 → 1.07 px (B; kept 12 → 9 of 32, within that bound 5 → 5). The hull is short
   of the opening by the recess' parallax (5–9 px at 2 m in tests/test_candidates.py,
   against ≈ 2 px for the refined pose). Not modelled: near the cut-off the blades
   hide the far cells completely, the lit chain covers only part of the opening and
   no pose fits (those frames mostly give no kept model_4 hypothesis; some keep a
   shorter model, model_2 / model_3, see the closing note).
   Not in the paper (``lip_emitters``, default **off**, see the end of this paragraph): a
   flush emitter (models 1–3) sits
   behind a bezel lip, the inner wall of the frame ring standing :func:`emitter_lip_m`
   below the emitter plane (6 mm for models 1–2, 4 mm for model_3, from the mesh). On
   every side the camera is beyond, the lip hides the emitter's rim and the polygon's
   side is the lip's bottom edge, inside the emitter by the lip's projected height
   (0.5–1 px at 2 m); on the other sides the emitter is seen to its edge. A hypothesis
   whose pose passes the filters is refined so that the emitter seen past its lip fits
   the polygon (:func:`refine_lip_pose`: the polygon corrected under the current pose
   with :func:`recessed_outline_px`'s geometry, then OpenCV's LM; the horizontal-emitter
   pose likewise), kept if it still passes, and its ``corners_px`` are the corrected
   corners (the emitter's, as the PnP uses them). Only passing poses: on every pose the
   stage was 2.4× slower on lab + office. Why, measured on the eligible lamps wholly in
   the image of benchmarks/candidates.py's surveys (seeds 101/202/303, profiles across
   each side of the rendered emitter, /tmp/s6a/prof.py in the closing note of issue 5):
   at the 0.8 iso-level the sides the camera is beyond lie −0.00 px (demo) / −0.06 px
   (lab + office) from the emitter's edge and the others +0.97 / +0.55 px, while the
   lip's projected height is 0.94 / 0.46 px; with the lip correction both kinds agree
   (sides beyond / others: +0.83 / +0.97 px demo, +0.41 / +0.55 px lab + office): what is
   left is the glare's uniform outward shift. Rendered model_2 / model_3 lamps with their bezel and a glaring
   emitter (tests/test_candidates.py): corner error 0.89 → 0.24 and 0.62 → 0.09 px,
   distance error 4.1 → 0.8 and 1.9 → 0.3 cm. Why off by default: on the synthetic surveys
   the glare's outward shift at the 0.8 iso-level is not cancelled any more by the lip on
   the near sides, so the corrected polygon is uniformly too large: demo (seeds 101/202/303,
   150 frames, 640×480 + 800×600, n = 652) median corner error 1.344 px (every row the
   blob's polygon) → 1.666 px (the own model's corrected row), median relative translation
   error of the best kept own-model hypothesis 0.031 → 0.040; lab + office (seeds
   101/202/303, both sizes, n = 1291) 0.846 → 1.100 px (dim lamps, no glare: 0.818 → 0.409;
   healthy 0.829 → 1.108), eligible lamp-frames with an own-model pose within 10 % of the
   distance 0.983 → 0.887. With ``subpixel_level`` 1.0 the corner error is 0.545 px (demo,
   640×480, n = 325; translation 0.012) and 0.821 px (lab + office, 640×480, n = 648), but
   there only 0.713 of the lab + office lamp-frames get a pose within 10 %, and level 1.0
   puts glare-free edges ~1.5 px inside (rendered lamps of tests/test_selection.py then
   fail its coarse-pose bound, model_2: 8.6 % > 8 %). The glare's size could not be read
   off a blob's own edge profile (closing note of issue 5), which is what it would take.
7. Filters on distance, roll, tilt (and reprojection error, cheirality), each
   failing test recorded in ``reason``. The reprojection tolerance is
   ``max(max_reproj_px, max_reproj_rel × longest polygon side)``: a fixed 3 px
   rejected near lamps whose polygon is a few px off (partly occluded, 1–2 m
   away, 300–700 px long); measured with benchmarks/candidates.py, demo seeds
   101/202, 150 frames, 640×480 + 800×600: recall 0.950 → 0.959 with
   ``max_reproj_rel = 0.02``, distractor rejection unchanged (229 of 229);
   lab seeds 101/202: 0.894 → 0.898. Not in the paper: blobs cut by the
   image border (:func:`truncated_by_border`) are rejected before PnP
   (``border_margin_px``, −1 disables):
   their polygon is the visible part of the emitter, not the emitter, so their
   pose is wrong, and the lamp is whole in neighbouring frames. Measured with
   benchmarks/candidates.py (office, seed 101, 640×480, 40 frames): 475 distractor
   blobs, nearly all windows of the far wall cut by the bottom edge; without the
   border test 35 % of them were rejected (before the world-tilt filter, step 8).
   With a frame pose (``border_pnp``, default on) a polygon with a side along the
   border (:func:`border_cut_corners`) that the test above lets through (cut across,
   at an end; with ``border_pnp_long_cuts`` also one cut along its length) is
   solved instead by the horizontal-emitter PnP in which the corners ending that side
   only have to lie on their other side's line, at or beyond the border
   (:func:`solve_horizontal_emitter_pose`, ``cut``): the emitter may run on out of
   view, which the unconstrained PnP cannot express. A hypothesis of such a blob of
   which less than ``border_min_inside_frac`` (0.5) lies in the image is rejected
   (reason ``border_cut``): every model longer than the visible part fits it. With
   the thin outline (6 px) and the corner completion, lab + office (1498): recall
   0.975 → 0.983, distractors 0.996 → 0.996 of 1311; demo (482): 0.971 → 0.996, 229 of
   229 rejected (long cuts included). ``border_pnp_long_cuts`` is off by default: it
   adds 3 + 4 lamp-frames of recall (lab + office 0.9887 → 0.9907, demo 0.9876 →
   0.9959, thin width 10 px) but sends every window pane cut by the bottom edge through
   the LM: office seed 101, 640×480, 20 frames interleaved in one process: 274.7 ms/frame
   (all of this off) → 420.7 (defaults) → 808.0 (with long cuts), load ≈ 6.
8. Not in the paper, frames with a camera pose (inputs ``frame_poses``: this
   frame's ``T_W_D``; ``extrinsic``: ``T_D_C``; world z up, DESIGN §2): the paper's
   "tilt from the ceiling plane" can be tested against the world's horizontal,
   which a camera-frame angle cannot. ``world_tilt_deg`` (:func:`world_tilt_deg`)
   is the angle of the hypothesis' emission direction from world down; above
   ``world_tilt_max_deg`` the reason is ``world_tilt``. Measured with
   benchmarks/candidates.py (office seeds 101/202 + lab seed 202, 640×480, filter
   off): the distractor blobs with a kept hypothesis (window panes of the far wall at
   10–20° elevation) have world tilt median 15°, 5th percentile 10°; eligible lamps
   median 1.2°, 90th percentile 6.5° (the synthetic lamps hang within 3° of
   horizontal). The PnP of a far grazing lamp is ill-conditioned, so with a pose a
   correspondence whose unconstrained poses all fail gets one more solution: the
   emitter constrained horizontal and facing down
   (:func:`solve_horizontal_emitter_pose`, 4 unknowns, closed form + LM;
   ``gravity_pnp``). Lab + office, 640×480, seeds 101/202: world filter at 10°
   without the constrained solve, distractors rejected 0.851 → 0.994 of 797, recall
   0.927 → 0.874; with it, recall 0.908 (0.947 with the 6 px thin rule), distractors
   0.994. A frame without a pose gets the camera-frame filters only
   (``world_tilt_deg`` NaN). The engine passes a per-frame stage its frame's row of
   ``frame_poses`` (docs/CONTRACTS.md §2).

Speed (issue 10). cProfile over 20 lab (seed 202) + 20 office (seed 101) frames, 640×480:
the stage's time went to the PnP and its LM fits (OpenCV's ``solvePnPRefineLM``, the
horizontal-emitter LM), Algorithm 1 (18 %: numpy calls on hulls of ~10–30 vertices), scipy's
``least_squares`` wrapper around MINPACK (17 %, of which MINPACK with our residuals 60 %),
contouring (``contourpy``'s wrapper: ``masked_invalid``, ``meshgrid``), ``np.allclose`` on
contour ends, pandas table assembly and frame-pose parsing. Made cheaper with the same
outputs: Algorithm 1's loop in plain floats with its scores kept between steps
(:func:`lampflow.polyfit._reduce`), MINPACK called directly (:func:`_lm`) with residuals and
Jacobian computed once per point (:func:`_last_value`), the contour generator built directly
(:func:`_iso_lines`), the table built column by column, the pose row and ``corners_px``
strings without pandas / json. The candidate tables are identical before and after
(``pandas.testing.assert_frame_equal``, exact) on those 40 frames, on 20 lab (101) + 20
office (202) frames at 800×600 and on demo seed 303 frames 6–15 (both sizes) and 84–97.
Alternated frame by frame in one process (2 cores shared with other jobs, load ≈ 11):
640×480 372.8 → 252.4 ms/frame (×0.68), 800×600 186.0 → 132.4 (×0.71); demo seed 303
frames 84–97 ×0.58, frames 6–15 ×0.72 (640×480) and ×0.84 (800×600; the recessed-emitter fit
of model_4, scipy's finite-difference LM, is left as it was). What remains is mostly PnP:
the blob loop is 54 % of the stage, OpenCV's LM refinement alone 9 %.
Second pass (issue 10, s7d), the same tables (``assert_frame_equal(check_exact=True)`` on every
frame of lab seed 303 (120 frames) and demo seed 303 (150) at 640×480, lab seed 303 (40) at
800×600 and office seed 101 (40), old module loaded under another name): the mask's passes
(opening, contours, components) in the padded box of its pixels (:func:`find_blobs`); labels
without OpenCV's statistics and ``minAreaRect`` of the rows' end pixels
(:func:`thin_saturated_components`); OpenCV's histogram and ``cv2.compare`` (:func:`bright_mask`);
Algorithm 1's loop in numba (:func:`lampflow.polyfit._reduce_nb`); the recessed-emitter fit
with the outline's side geometry computed once and its element-wise tail in numba
(:func:`_recessed_outline_fn`) and ``least_squares`` replaced by the same MINPACK call with the
same finite differences (:func:`_lm_2point`); louvre figures only for contours with a
neighbour; no ``np.roll`` / ``np.clip`` / pandas column selection on the hot path; the str
columns built as such. One exception to bit-identity: the in-image fraction of a border-cut
hypothesis of a convex polygon is clipped in floats (:func:`_convex_inside_fraction`), equal to
shapely's to < 1e-12 (it is only compared with ``border_min_inside_frac``). Alternated frame by
frame in one process (``/tmp/s7d/cmp.py``, 2 cores shared, load 8–10): lab 640×480 93.9 →
65.8 ms/frame (×0.70), demo 80.4 → 45.0 (×0.56), lab 800×600 ×0.63, office ×0.71. Left: OpenCV's ``solvePnPRefineLM`` (~10 % of the lab stage), the horizontal-emitter LMs
(MINPACK calling back into numpy + ``cv2.projectPoints``), the sub-pixel corners.

Angles of a hypothesis, from ``T_C_O = [R | t]`` (camera ← lamp), with
``n = R[:, 2]`` the lamp's emission direction (+z_O, towards the floor) in the
camera frame and ``r = t / |t|`` the viewing ray to the emitter centre:

* ``distance_m = |t|`` (camera centre to emitter centre).
* ``tilt_deg = asin(-n · r)``: angle between the viewing ray and the lamp's
  (ceiling) plane, positive when the emitter faces the camera. 90° = looking
  straight up at the lamp, 0° = grazing; negative = seen from behind. For a
  horizontal ceiling lamp this is the elevation of the lamp above the camera's
  horizon, independent of how the camera is held. Kept if in
  [``tilt_min_deg``, ``tilt_max_deg``] = [10°, 90°] (paper).
* ``roll_deg = atan2(n_x, n_y)``: the roll of the camera about its optical axis
  implied by the hypothesis if the lamp hangs horizontally — the angle from the
  image's downward axis (+v) to the image-plane projection of the emission
  direction, in (−180°, 180°]. Like the paper, the stage assumes the camera is
  held roughly upright and keeps |roll| ≤ ``roll_max_deg`` = 20° (with or without
  a frame pose; with one, ``world_tilt_deg`` adds the world-frame test, step 8). For a camera rolled by ρ
  and pitched up by any angle < 90° a ceiling lamp gives exactly ρ; a bright
  rectangle on a side wall gives about ±90°, one on the floor (a reflection)
  about 180°. When the emission direction is within ``roll_free_cone_deg`` of
  the optical axis (looking straight at the emitter) the roll is undefined —
  any rotation about the axis shows the same lamp — and the roll test is not
  applied (the value is still reported).

Hypotheses are generated, per blob and per model with ``k`` corners, as follows.
The fitted polygon is ordered like a lamp's emitter seen from below (the
emitter corners are counter-clockwise seen from +z_O; projected, that is a
negative shoelace area in (u, v) with v down — counter-clockwise on screen).
Correspondence ``s`` pairs emitter corner ``j`` with image corner ``(j+s) mod k``;
a cyclic-shift symmetry by ``r`` in ``emitter_symmetries`` maps ``s`` to ``s−r``
with the *same physical pose*, so one representative (smallest ``s``) per orbit is
solved: 2 hypotheses for a rectangle (long side along either pair of image
sides), 1 for a square, 1 for a circle (``emitter_kind == "circle"``: every shift
is a symmetry). Mirror permutations are ignored: they would show the emitter
from above.

Output ``candidates`` (one row per hypothesis, plus one row per blob that yields
none, with ``model_id == ""``), columns:

========== ======= ==========================================================
blob_id    int     blob index in this frame (0-based, ordered by bbox_y0, bbox_x0)
hyp_id     int     hypothesis index in this frame (0-based), -1 for blob-only rows
model_id   str     catalogue model id ("" for blob-only rows)
k          int     number of polygon corners fitted (0 if none)
corners_px str     JSON list of [u, v] (frame px): the fitted polygon, in the
                   order of the model's ``emitter_corners`` (the PnP correspondence);
                   a recessed emitter's rows (model_4, step 6): its opening as the
                   hypothesis' pose projects it; a flush emitter behind a bezel lip
                   (models 1–3, ``lip_emitters``, step 6): the polygon corrected for
                   the lip under that model's pose (so a blob's rows differ by model);
                   blob-only rows: the polygon for the smallest catalogue k, or
                   the blob's hull when no polygon could be fitted
blob_area_px float area of the blob's member contours (``cv2.contourArea`` summed), px²;
                   a thin blob (step 4): the area of its edge-level contours
bbox_x0 … bbox_y1 int  blob bounding box, px, inclusive-exclusive (x1 = x0 + width);
                   a thin blob: of its edge-level contours
tx … qw    float   ``T_C_O`` from PnP (m, scalar-last quaternion); NaN for blob-only rows
distance_m float   |t|, m
roll_deg   float   see above, degrees
tilt_deg   float   see above, degrees
world_tilt_deg float emission direction from world down (step 8), degrees; NaN without a pose
reproj_px  float   RMS distance between fitted and reprojected corners, px (a border-cut
                   blob's rows: with its cut corners' residuals, step 7)
kept       bool    passed every filter (goes on to the tensor stage)
reason     str     "" when kept, else ";"-joined failures among: ``behind_camera``,
                   ``reproj``, ``distance``, ``roll``, ``tilt``, ``world_tilt``,
                   ``border_cut`` (a border-cut blob's emitter mostly out of view); blob-only rows:
                   ``area`` (blob smaller than ``min_blob_area_px``), ``no_peak`` (no
                   pixel ≥ max(``T_P``, ``peak_min_level``): no saturated core), ``border``
                   (a side of the fitted polygon lies along the image edge, within
                   ``border_margin_px``: the polygon is truncated, so is its pose), ``hull``
                   (hull has fewer than k vertices), ``no_model`` (no model has
                   k ≥ 4 corners)
t_lower    int     T_L of this frame (grey level)
t_upper    int     T_U of this frame (grey level); the binary image is smoothed ≥ T_U
========== ======= ==========================================================
"""
from __future__ import annotations

import functools
import math
from typing import Any

import cv2
import numba
import numpy as np
import pandas as pd
from scipy.ndimage import uniform_filter1d
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation
from shapely.geometry import MultiPoint, Polygon
from shapely.geometry import box as shapely_box

from lampflow.polyfit import fit_polygon, polygon_alternatives, refine_polygon_sides, signed_area
from lampflow.transforms import POSE_COLUMNS

# numba's on-disk cache records the module's name and imports it again when loading: cache only
# for the package's own module (a copy loaded under another name, e.g. for an A/B comparison,
# compiles in memory instead of failing on a cache written under another name)
_NB_CACHE = __name__.startswith("lampflow.")

COLUMNS = (["blob_id", "hyp_id", "model_id", "k", "corners_px", "blob_area_px",
            "bbox_x0", "bbox_y0", "bbox_x1", "bbox_y1"] + list(POSE_COLUMNS)
           + ["distance_m", "roll_deg", "tilt_deg", "world_tilt_deg", "reproj_px", "kept", "reason",
              "t_lower", "t_upper"])

DEFAULT_PARAMS: dict[str, Any] = {
    "box_kernel": 3,
    "hist_smooth": 11,
    "b_upper": 1.0,
    "b_lower": 0.015,
    "require_peak": True,
    "peak_min_level": 230,
    "core_split": True,
    "core_split_max_fill": 0.5,
    "opening_kernel": 3,
    "thin_max_width_px": 6.0,
    "thin_min_aspect": 4.0,
    "thin_outline_max_width_px": 10.0,
    "thin_outline_grow_px": 6.0,
    "thin_outline_min_aspect": 3.0,
    "merge_distance_px": 6,
    "louvre_merge": True,
    "louvre_gap_ratio": 2.0,
    "louvre_align_min": 0.75,
    "louvre_max_depth_ratio": 1.5,
    "louvre_max_gap_depth": 4.0,
    "louvre_min_fill": 0.15,
    "louvre_end_gap_tol": 0.25,
    "louvre_border_clip": 0.3,
    "recessed_emitters": True,
    "recess_min_cells": 3,
    "recess_short_side": 0.6,
    "recess_short_max_reproj": 10.0,
    "lip_emitters": False,
    "min_blob_area_px": 20.0,
    "border_margin_px": 1.5,
    "border_side_ratio": 0.5,
    "border_complete_max_frac": 0.15,
    "polygon_alt_ratio": 2.0,
    "border_pnp": True,
    "border_pnp_long_cuts": False,
    "border_min_inside_frac": 0.5,
    "subpixel_corners": True,
    "subpixel_band_px": 1.5,
    "subpixel_level": 0.8,
    "subpixel_end_frac": 0.15,
    "subpixel_max_shift_px": 3.0,
    "subpixel_max_spread_px": 0.35,
    "roll_max_deg": 20.0,
    "roll_free_cone_deg": 15.0,
    "tilt_min_deg": 10.0,
    "tilt_max_deg": 90.0,
    "world_tilt_max_deg": 10.0,
    "gravity_pnp": True,
    "distance_min_m": 0.3,
    "distance_max_m": 15.0,
    "max_reproj_px": 3.0,
    "max_reproj_rel": 0.02,
    "pnp_method": "planar_lm",
}


# --------------------------------------------------------------------------- blobs
PIXEL_CORNERS = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])


def smoothed_histogram(image: np.ndarray, hist_smooth: int = 11) -> np.ndarray:
    """``F̂``: the normalized histogram ``F[k] = f[k]·256/(m·n)`` (paper eq. 3) of a
    uint8 image, smoothed by a centred ``hist_smooth``-sample moving average.

    Bins outside 0…255 count as empty (zero padding), so a saturation peak at 255
    is averaged with the empty bins beyond it, as a plain moving average does.
    Returns (256,) float64 with mean 1 before smoothing.
    """
    img = np.asarray(image)
    if img.dtype == np.uint8 and img.ndim == 2:     # OpenCV's histogram: the same counts, ~3x faster
        f = cv2.calcHist([np.ascontiguousarray(img)], [0], None, [256], [0, 256]).ravel().astype(float)
    else:
        f = np.bincount(img.ravel(), minlength=256)[:256].astype(float)
    F = f * 256.0 / img.size
    if hist_smooth <= 1:
        return F
    return uniform_filter1d(F, size=int(hist_smooth), mode="constant", cval=0.0)


def histogram_thresholds(F_hat: np.ndarray, b_upper: float = 1.0,
                         b_lower: float = 0.015, edge_bins: int = 11) -> tuple[int, int]:
    """The paper's thresholds ``(T_L, T_U)`` from the smoothed histogram ``F̂``.

    Read literally, ``T_L = max{k | F̂[k] < B_u}`` is 255 for almost every image
    (the top bins are nearly empty), which contradicts the paper's description
    ("using T_L … the background is mainly removed", Fig. th). What the paper
    describes is the end of region (i), the dense background mass: ``T_L`` is
    the first grey level *after* the last dense bin (``F̂ ≥ B_u``) that precedes
    the bright flat region (ii). We therefore scan down from 255: skip a dense
    saturation peak (region iii) if there is one, skip the sparse region (ii),
    and put ``T_L`` one above the first dense bin met — i.e.
    ``T_L = 1 + max{k < k_iii | F̂[k] ≥ B_u}`` where ``k_iii`` is the start of the
    top dense run (256 when there is none). The peak is looked for within the top
    ``edge_bins`` (= the moving-average width) grey levels, because zero padding
    dilutes ``F̂`` at 255 itself. Without the peak rule a frame whose lamps
    saturate more than ~4 % of the pixels would get ``T_L = 256`` (measured:
    demo scene, seed 101, a lamp at 1.3 m lost in 2 frames before this rule
    looked below 255).

    ``T_U = min{k ≥ T_L | dF̂[k] > B_l}`` with the forward difference
    ``dF̂[k] = F̂[k+1] − F̂[k]``: the grey level where the histogram starts rising
    after ``T_L``. When the histogram never rises after ``T_L`` (no saturated
    source) ``T_U = T_L``. The paper means this rise to be the one towards the
    saturation peak; when region (ii) has a bump of its own (a lit housing side,
    a white wall) the first rise is that bump, see :func:`peak_threshold` for
    how the stage deals with it.

    Returns integer grey levels with ``0 ≤ T_L ≤ T_U ≤ 255``.
    """
    F_hat = np.asarray(F_hat, float)
    dense = F_hat >= b_upper
    k = 255
    while k > 255 - edge_bins and not dense[k]:   # the moving average's diluted top edge
        k -= 1
    if not dense[k]:
        k = 255                          # no saturation peak: all of the top is region (ii)
    while k >= 0 and dense[k]:          # region (iii): dense saturation peak
        k -= 1
    while k >= 0 and not dense[k]:      # region (ii): sparse bright values
        k -= 1
    t_lower = min(k + 1, 255) if k >= 0 else 0
    dF = np.diff(F_hat)                 # dF[k] = F̂[k+1] − F̂[k], k = 0 … 254
    rising = np.nonzero(dF[t_lower:] > b_lower)[0] if t_lower < 255 else np.array([], int)
    t_upper = t_lower + int(rising[0]) if len(rising) else t_lower
    return int(t_lower), int(t_upper)


def peak_threshold(F_hat: np.ndarray, t_lower: int, b_lower: float = 0.015) -> int:
    """``T_P``: the foot of the rise that leads into the top peak (region iii) of ``F̂``.

    The paper's rise test ``dF̂[k] > B_l`` applied to the *last* rise instead of the
    first: ``r`` = the highest ``k ≥ T_L`` with ``dF̂[k] > B_l``; from ``r + 1`` walk
    down while ``F̂`` stays above half the peak (``max F̂[r+1:]``; noise inside a
    broad saturation peak can itself exceed ``B_l``), then down the rising flank
    while ``dF̂[k−1] > B_l``; ``T_P`` is its foot. ``T_P = T_L`` when nothing rises.
    Returned clipped to ``T_U ≤ T_P ≤ 255``.
    """
    F_hat = np.asarray(F_hat, float)
    dF = np.diff(F_hat)
    rising = np.nonzero(dF[t_lower:] > b_lower)[0] if t_lower < 255 else np.array([], int)
    if not len(rising):
        return int(t_lower)
    k = t_lower + int(rising[-1]) + 1
    half = 0.5 * F_hat[k:].max()
    while k > t_lower and F_hat[k - 1] >= half:
        k -= 1
    while k > t_lower and dF[k - 1] > b_lower:
        k -= 1
    first_rise = t_lower + int(rising[0])
    return int(max(k, first_rise))


def box_smooth(frame: np.ndarray, box_kernel: int = 3) -> np.ndarray:
    """uint8 greyscale frame smoothed by the normalized ``box_kernel`` × ``box_kernel`` box filter."""
    img = np.asarray(frame)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    img = img.astype(np.uint8, copy=False)
    return cv2.blur(img, (int(box_kernel), int(box_kernel))) if box_kernel > 1 else img


def bright_mask(frame: np.ndarray, box_kernel: int = 3, hist_smooth: int = 11,
                b_upper: float = 1.0, b_lower: float = 0.015,
                peak_min_level: int = 0) -> tuple[np.ndarray, np.ndarray, int, int, int]:
    """Box-filter the frame, pick ``(T_L, T_U)`` and ``T_P`` and threshold.

    Returns ``(mask, peak_mask, T_L, T_U, T_P)``: uint8 0/255 images of
    ``smoothed ≥ T_U`` (the paper's binary image) and
    ``smoothed ≥ max(T_P, peak_min_level)`` (saturated cores).
    """
    smooth = box_smooth(frame, box_kernel)
    F_hat = smoothed_histogram(smooth, hist_smooth)
    t_lower, t_upper = histogram_thresholds(F_hat, b_upper, b_lower, max(int(hist_smooth), 1))
    t_peak = peak_threshold(F_hat, t_lower, b_lower)
    # cv2.compare: the same 0/255 images as np.where(smooth >= level, 255, 0), ~30x faster
    mask = cv2.compare(smooth, int(t_upper), cv2.CMP_GE)
    peak = cv2.compare(smooth, int(max(t_peak, int(peak_min_level))), cv2.CMP_GE)
    return mask, peak, t_lower, t_upper, t_peak


def thin_saturated_components(mask: np.ndarray, opened: np.ndarray, peak_mask: np.ndarray | None,
                              max_width_px: float, min_aspect: float, min_area_px: float) -> np.ndarray:
    """Pixels of the thin, elongated, saturated components of ``mask`` that the opening damaged.

    A component (8-connected) of the un-opened ``mask`` is returned whole when it
    holds a pixel of ``peak_mask`` (a saturated core; any pixel if ``peak_mask`` is
    None), the opening removed some of it, its minimum-area rectangle
    (``cv2.minAreaRect`` of its pixel centres, + 1 px for the pixel size) is at most
    ``max_width_px`` wide and at least ``min_aspect`` times longer than wide, and it
    covers ≥ ``min_area_px`` pixels. That is a far lamp seen at grazing elevation
    (a band 1–4 px wide that a 3×3 opening erases or cuts at its acute ends); the
    opening's targets — specks, ragged rims, thin bridges between two bright
    areas — are not elongated, not saturated, or part of a wide component.
    Returns a 0/1 uint8 image (same shape).
    """
    out = np.zeros_like(mask)
    if max_width_px <= 0:
        return out
    # labels only (cv2.connectedComponentsWithStats took ~4x as long); the box and pixel count
    # of the few components that lost pixels and are saturated are taken below
    n, labels = cv2.connectedComponents(mask, connectivity=8)
    if n <= 1:
        return out
    lost = np.bincount(labels[(mask > 0) & (opened == 0)], minlength=n)
    sat = (np.bincount(labels[(np.asarray(peak_mask) > 0) & (mask > 0)], minlength=n) > 0
           if peak_mask is not None else np.ones(n, bool))
    cand = np.flatnonzero((lost > 0) & sat)
    cand = set(cand[cand > 0].tolist())
    if not cand:
        return out
    # a component's box is that of its outer contour (one per 8-connected component)
    contours, _ = cv2.findContours(np.asarray(mask, np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    for c in contours:
        i = int(labels[c[0, 0, 1], c[0, 0, 0]])
        if i not in cand:
            continue
        x, y, w, h = cv2.boundingRect(c)
        comp = labels[y:y + h, x:x + w] == i
        if np.count_nonzero(comp) < min_area_px or max(w, h) < min_aspect:
            continue
        # minAreaRect of the pixel centres: of the rows' end pixels (the same hull, so the same
        # rectangle; raster order, a row's single pixel once), not of all of them
        rows = np.flatnonzero(comp.any(axis=1))
        sub = comp[rows]
        left, right = sub.argmax(axis=1), w - 1 - sub[:, ::-1].argmax(axis=1)
        keep = np.ones(2 * len(rows), bool)
        keep[1::2] = right != left
        pts = np.column_stack([np.column_stack([left, right]).ravel(), np.repeat(rows, 2)])[keep]
        (_, _), (a, b), _ = cv2.minAreaRect(pts.astype(np.float32))
        wid, length = min(a, b) + 1.0, max(a, b) + 1.0
        if wid <= max_width_px and length >= min_aspect * wid:
            out[y:y + h, x:x + w] |= comp.astype(np.uint8)
    return out


@functools.lru_cache(maxsize=64)
def _pixel_grid(ny: int, nx: int) -> tuple[np.ndarray, np.ndarray]:
    """The (x, y) pixel grid of a crop shape. A few recent shapes only: an unbounded (4096-entry)
    dict of grids kept ~1 MB per frame over a survey (a worker's RSS 182 -> 1350 MB over 600 lab
    frames, benchmarks/end_to_end.py metadata records)."""
    return tuple(np.meshgrid(np.arange(nx, dtype=np.float64), np.arange(ny, dtype=np.float64)))


def _iso_lines(z: np.ndarray, level: float) -> list[np.ndarray]:
    """``contourpy.contour_generator(z=z, line_type=LineType.Separate).lines(level)`` of a
    finite float64 image, without the wrapper's per-call work.

    The wrapper masks invalid values (``np.ma.masked_invalid``: none here, the crops come
    from a uint8 frame) and builds the pixel grid by ``np.meshgrid`` on every call; that was
    ~60 % of the contouring time (cProfile, 20 lab + 20 office frames, closing note of
    issue 10). This builds the same serial generator with the same arguments (grid cached
    per crop shape), so the lines are the same.
    """
    import contourpy
    from contourpy.chunk import calc_chunk_sizes

    z = np.asarray(z, np.float64)
    ny, nx = z.shape
    grid = _pixel_grid(ny, nx)
    y_chunk, x_chunk = calc_chunk_sizes(None, None, None, ny, nx)
    cls = contourpy.SerialContourGenerator
    gen = cls(grid[0], grid[1], z, None, x_chunk_size=x_chunk, y_chunk_size=y_chunk,
              line_type=contourpy.LineType.Separate, fill_type=cls.default_fill_type,
              corner_mask=cls.supports_corner_mask(), quad_as_tri=False, z_interp=contourpy.ZInterp.Linear)
    return gen.lines(float(level))


def iso_edge_points(smooth: np.ndarray, level: float, bbox: tuple[int, int, int, int],
                    pad: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel iso-contour of ``smooth`` at ``level`` around a blob, with edge normals.

    Marching squares (``contourpy``, matplotlib's contouring library) on the crop
    ``bbox`` ± ``pad`` px: the sub-pixel version of the thresholded blob's outline,
    in frame px (pixel centres at integer coordinates). Returns ``(points (n, 2),
    normals (n, 2))``, the normals being the unit image gradient (dark → bright)
    bilinearly sampled at each point (zero where the gradient vanishes).
    """
    x0, y0, x1, y1 = bbox
    H, W = smooth.shape[:2]
    xa, ya, xb, yb = max(x0 - pad, 0), max(y0 - pad, 0), min(x1 + pad, W), min(y1 + pad, H)
    z = np.asarray(smooth[ya:yb, xa:xb], np.float64)
    if z.shape[0] < 2 or z.shape[1] < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    lines = _iso_lines(z, level)
    if not lines:
        return np.zeros((0, 2)), np.zeros((0, 2))
    pts = np.concatenate(lines).astype(np.float64)
    gy, gx = np.gradient(z)
    g = np.stack([cv2.remap(a.astype(np.float32), pts[:, 0].astype(np.float32)[:, None],
                            pts[:, 1].astype(np.float32)[:, None], cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REPLICATE).ravel() for a in (gx, gy)], axis=1)
    norm = np.linalg.norm(g, axis=1, keepdims=True)
    normals = np.divide(g, norm, out=np.zeros_like(g), where=norm > 0)
    return pts + (xa, ya), normals


def edge_level(smooth: np.ndarray, level: float, bbox, f: float) -> float:
    """The emitter-edge iso-level of a blob: ``bg + f·(level − bg)``, ``bg`` the median of the
    pixels below ``level`` in the blob's box ± 4 px (``level`` itself when ``f ≥ 1``)."""
    if f >= 1.0:
        return float(level)
    x0, y0, x1, y1 = bbox
    crop = smooth[max(y0 - 4, 0):y1 + 4, max(x0 - 4, 0):x1 + 4]
    below = crop[crop < level]
    bg = float(np.median(below)) if below.size else float(level)
    return bg + f * (float(level) - bg)


def refine_corners(poly: np.ndarray, smooth: np.ndarray, level: float, bbox, params: dict[str, Any]) -> np.ndarray:
    """Sub-pixel corners of a fitted polygon (:func:`lampflow.polyfit.refine_polygon_sides`
    on the blob's iso-contour at the threshold ``level``); ``poly`` unchanged when off."""
    if not params["subpixel_corners"] or len(poly) < 3:
        return poly
    level = edge_level(smooth, level, bbox, float(params["subpixel_level"]))
    pts, normals = iso_edge_points(smooth, level, bbox)
    short = float(np.min(np.linalg.norm(np.roll(poly, -1, axis=0) - poly, axis=1)))
    band = min(float(params["subpixel_band_px"]), 0.25 * short)
    return refine_polygon_sides(poly, pts, normals, band_px=band, end_frac=float(params["subpixel_end_frac"]),
                                max_shift_px=float(params["subpixel_max_shift_px"]),
                                max_spread_px=float(params["subpixel_max_spread_px"]))


def thin_blob_outline(blob: dict[str, Any], smooth: np.ndarray, mask: np.ndarray, level: float, f: float,
                      max_width_px: float, grow_px: float = 6.0, max_pad_px: int = 64,
                      min_aspect: float = 0.0) -> list[np.ndarray] | None:
    """Outline of a thin blob at the emitter-edge iso-level instead of the threshold.

    A far lamp seen at grazing elevation is a band 2–4 px wide; blurred (optics, sensor,
    the 3×3 box filter) its profile across the band barely reaches saturation, so at
    ``T_U`` (≈ 242, just under saturation) the binary blob is only the profile's crest,
    1–2 px wide — often broken into pieces that the opening then removes — whose contour
    area falls under ``min_blob_area_px`` and whose hull is not the emitter's shape. The
    emitter's edge is where the sub-pixel refinement looks for it, the iso-level
    ``bg + f·(T_U − bg)`` (:func:`edge_level`, ``f`` = ``subpixel_level``); the closed
    iso-contours of ``smooth`` at that level (marching squares by ``contourpy``, as in
    :func:`iso_edge_points`) that contain the blob's pixels are the band's outline.
    Measured on lab seed 202, 640×480, frame 11, lamp L024 (model_1, 9.97 m, 10.2°
    elevation): across the band the ground-truth emitter is 3.1 px tall, the crest
    above ``T_U`` 1 px, the level-206 contour 3.1 px.

    Applied when the blob's minimum-area rectangle (pixel squares) is at most
    ``max_width_px`` wide. The crop around the blob grows (×2, up to ``max_pad_px``)
    until the contours are closed. Returns the contours (frame px, closed), or None
    — the blob stays as it is — when it is not thin, a contour stays open, or a contour
    point lies more than ``grow_px`` from every pixel of the (un-opened) binary ``mask``:
    then the level joins the crest to a dimmer bright area (a lit housing side, a wall)
    rather than widening it by the blur. Hand-written: OpenCV's contours are pixel-quantised.
    """
    from matplotlib.path import Path as MplPath

    pts = np.asarray(blob["points"], float)
    if max_width_px <= 0 or len(pts) < 4:
        return None
    (_, _), (a, b), _ = cv2.minAreaRect(pts.astype(np.float32))
    if min(a, b) > max_width_px or max(a, b) < min_aspect * min(a, b):
        return None
    lev = edge_level(smooth, level, blob["bbox"], f)
    centres = pts.reshape(-1, 4, 2).mean(1)     # boundary pixel centres (points are their corners)
    x0, y0, x1, y1 = blob["bbox"]
    H, W = smooth.shape[:2]
    pad = int(math.ceil(grow_px)) + 1
    while True:
        xa, ya, xb, yb = max(x0 - pad, 0), max(y0 - pad, 0), min(x1 + pad, W), min(y1 + pad, H)
        z = np.asarray(smooth[ya:yb, xa:xb], np.float64)
        if z.shape[0] < 2 or z.shape[1] < 2:
            return None
        lines = _iso_lines(z, lev)
        loops, inside, is_open = [], np.zeros(len(centres), bool), False
        for ln in lines:
            ln = np.asarray(ln, float) + (xa, ya)
            if len(ln) < 4:
                continue
            hit = MplPath(ln).contains_points(centres)
            if not hit.any():
                continue
            # np.allclose(ln[0], ln[-1]) (rtol 1e-5, atol 1e-8) on two floats, written out:
            # its per-call overhead was 4 % of the stage (cProfile, closing note of issue 10)
            (ua, va), (ub, vb) = ln[0].tolist(), ln[-1].tolist()
            is_open |= not (abs(ua - ub) <= 1e-8 + 1e-5 * abs(ub) and abs(va - vb) <= 1e-8 + 1e-5 * abs(vb))
            loops.append(ln)
            inside |= hit
        whole = xa == 0 and ya == 0 and xb == W and yb == H
        if not is_open or pad >= max_pad_px or whole:
            break
        pad *= 2
    if is_open or not loops or not inside.all():
        return None
    # every contour point within grow_px of a pixel above T_U: the level region is the
    # crest widened by the blur, not the crest joined to another, dimmer bright area
    outline = np.concatenate(loops)
    far = cv2.distanceTransform(np.where(mask[ya:yb, xa:xb] > 0, 0, 1).astype(np.uint8), cv2.DIST_L2, 3)
    ij = np.clip(np.round(outline - (xa, ya)).astype(int), 0, [xb - xa - 1, yb - ya - 1])
    if float(far[ij[:, 1], ij[:, 0]].max()) > grow_px:
        return None
    return loops


def thin_blob_outlines(blobs: list[dict[str, Any]], smooth: np.ndarray, mask: np.ndarray, level: float,
                       f: float, max_width_px: float, grow_px: float = 6.0,
                       min_aspect: float = 0.0) -> list[dict[str, Any]]:
    """Blobs with the outline of each thin saturated blob replaced by :func:`thin_blob_outline`'s.

    A replaced blob's ``points`` are its contours' vertices (sub-pixel), ``area`` their
    area, ``bbox`` their bounding box. Blobs whose pixels lie wholly inside those contours
    (other pieces of the same broken crest) join it (``n_contours`` adds up) and are
    dropped from the list; when another blob lies partly inside, the outline is not used.
    Returns the blobs ordered like :func:`find_blobs`.
    """
    from matplotlib.path import Path as MplPath

    if max_width_px <= 0 or not blobs:
        return blobs
    out = [dict(b) for b in blobs]
    gone = [False] * len(out)
    # boundary pixel centres of the blobs as found (points are their pixel squares' corners)
    centres = [np.asarray(b["points"], float).reshape(-1, 4, 2).mean(1) for b in blobs]
    for i, blob in enumerate(out):
        if gone[i] or not blob["peak"] or blob.get("core_split"):
            continue
        loops = thin_blob_outline(blob, smooth, mask, level, f, max_width_px, grow_px, min_aspect=min_aspect)
        if loops is None:
            continue
        outline = np.concatenate(loops)
        lo, hi = np.floor(outline.min(0)), np.ceil(outline.max(0))
        bbox = (int(lo[0]), int(lo[1]), int(hi[0]) + 1, int(hi[1]) + 1)
        paths = [MplPath(ln) for ln in loops]
        absorbed, ok = [], True
        for j, other in enumerate(out):
            if j == i or gone[j]:
                continue
            ox0, oy0, ox1, oy1 = other["bbox"]
            if ox0 >= bbox[2] or ox1 <= bbox[0] or oy0 >= bbox[3] or oy1 <= bbox[1]:
                continue
            c = centres[j]
            hit = np.zeros(len(c), bool)
            for pth in paths:
                hit |= pth.contains_points(c)
            if hit.all():
                absorbed.append(j)
            elif hit.any():
                ok = False
                break
        if not ok:
            continue
        for j in absorbed:
            gone[j] = True
        out[i] = {**blob, "points": outline, "area": float(sum(abs(signed_area(ln)) for ln in loops)),
                  "bbox": bbox, "n_contours": blob.get("n_contours", 1) + sum(out[j].get("n_contours", 1)
                                                                              for j in absorbed),
                  "peak": True}
    kept = [b for b, g in zip(out, gone) if not g]
    kept.sort(key=lambda b: (b["bbox"][1], b["bbox"][0]))
    return kept


def _chain_axes(c0: np.ndarray, c1: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Unit direction from centroid ``c0`` to ``c1`` and its left normal; None when they coincide."""
    u = c1 - c0
    L = np.hypot(*u)
    if L <= 0:
        return None
    u = u / L
    return u, np.array([-u[1], u[0]])


def louvre_groups(contours: list, peak: list[bool], gap_ratio: float = 2.0, align_min: float = 0.75,
                  max_depth_ratio: float = 1.5, max_gap_depth: float = 4.0,
                  min_fill: float = 0.15, end_gap_tol: float = 0.0, border_clip: float = 0.0,
                  shape: tuple[int, int] | None = None, ends: list | None = None) -> list[tuple[int, int]]:
    """Pairs ``(i, j)`` of contours that are neighbouring cells of one louvre.

    The cells of a louvred luminaire are pieces of one emitter cut by parallel blades:
    seen from anywhere, two neighbouring cells lie side by side along the chain with
    their facing sides of about the same length and aligned, separated by a blade's
    shadow that is shorter than those sides and than a few cell depths. For each pair
    of contours, with ``u`` the direction between their centroids
    and ``n`` ⟂ ``u``, the extents of their hulls along ``n`` (``w``: the facing sides)
    and along ``u`` (``t``: the cell depths) and the gap ``g`` between the hulls (shapely
    distance) must satisfy

    * the ``n``-intervals overlap by ≥ ``align_min`` × the longer one (parallel, equal width, collinear);
    * ``g ≤ gap_ratio × min(w)`` (a blade's shadow is at most its pitch, 77 mm, against
      the 160 mm emitter width; up to 1.4 × in perspective, measured);
    * ``t ≤ max_depth_ratio × w`` for both (a cell is not elongated along the chain:
      two lamps of a row, end to end, are);
    * ``g ≤ max_gap_depth ×`` the thicker contour's thickness (short side of its
      minimum-area rectangle): two parallel lamps side by side are separated by many
      times their width (demo rows 1.2 m apart, lab 1.6 m, 0.16 m wide emitters: 6.5
      and 9), a cell's gap reaches 4 × its depth only a few degrees before the louvre's
      cut-off. Not the extent along ``u``: lamps seen obliquely are skewed against
      ``u`` and that extent is not their width (lab benchmark, seed 101, 640×480:
      three lamps merged into one blob, recall 0.963 → 0);
    * the two contours fill ≥ ``min_fill`` of the convex hull of both (a cell pair
      and the blade shadow between them are one opening: 0.18–0.84 in the rendered
      views of tests/test_candidates.py; two lamps 1.2 / 1.6 m apart: 0.24 / 0.19,
      so this only drops far-apart specks).

    ``border_clip`` > 0 (with ``shape``, the frame's (H, W)): in a pair with a contour
    touching the image border, the border cuts that cell short, so the alignment is taken
    against the shorter facing side (the cut cell lies along its neighbour's), if both are
    thin across the chain: thickness ≤ ``border_clip`` × the longer facing side (cells near
    the cut-off: ≤ 0.28 on the r40 route; two lamps' blobs, one cut by the border: 0.46,
    r40 frame 259, merged at 0.5), and the cut cell's end away from the border lines up with
    its neighbour's (within 1 − ``align_min`` of the longer side; a lamp and a lit patch at
    the border, r40 frame 333, were merged without this). Such a pair joins a chain started
    by pairs that pass without this rule, never starts one (two single lamps of a row at
    grazing view, one cut by the border: benchmark office s202 frame 19). r40 route, L006
    at the right edge: cells 5–42 px long failed the alignment at 0.29–0.74.

    ``end_gap_tol`` > 0: a chain is extended past its end cell ``e`` (neighbour ``p`` in
    the chain, direction ``u`` = p → e) by a contour ``s`` beyond it whose gap to ``e`` is
    the chain's own blade gap ``g(p, e)`` within ``end_gap_tol`` × it + 1 px, whose
    extent across ``u`` lies within ``e``'s (≥ ``align_min`` of its own) and whose depth
    along ``u`` is at most ``max_depth_ratio`` × ``e``'s + 1 px. That is the last cell
    before the cut-off: a 1–2 px sliver of reflector seen between the last blade and the
    frame wall, whose pair with ``e`` fails the fill test (its pixel-centre contour has
    almost no area) or, thresholded only in part, the alignment; left alone it is a blob
    of its own fitted as a whole lamp 10–16 m away (r40 route: 13 of the 60 accepted false
    detections in model_4 openings of lamps wholly in view). Equal gaps are what a louvre's
    regular blade pitch gives and two separate lamps do not. These pairs ``(e, s)`` are
    returned with the others, or appended to ``ends`` when a list is given (so that
    :func:`find_blobs` can absorb ``s`` without adding its partial outline to the blob's).

    A chain starts from two saturated contours that pass; an unsaturated one (a thin or
    dim cell at the chain's far end, below the saturated-core level) joins only through a
    passing pair with a chain member. So a single-contour emitter and a lit housing side
    beside it (which pass the tests as a pair: tests/test_candidates.py) stay apart, and
    the side fails the alignment against any single cell of a chain (its facing extent is
    the lamp's length, a cell's the lamp's width).

    Hand-written (a few dozen contours per frame): OpenCV has no grouping of this kind.
    """
    idx = [i for i in range(len(contours)) if len(contours[i]) >= 3]
    if len(idx) < 2 or not any(peak[i] for i in idx):
        return []
    hulls = [cv2.convexHull(contours[i]).reshape(-1, 2).astype(float) for i in idx]
    lo = np.array([h.min(0) for h in hulls])
    hi = np.array([h.max(0) for h in hulls])
    size = (hi - lo).max(1) + 1.0
    clip = np.zeros(len(hulls), bool)      # touching the image border (border_clip)
    if border_clip > 0 and shape is not None:
        clip = (lo <= 0).any(1) | (hi[:, 0] >= shape[1] - 1) | (hi[:, 1] >= shape[0] - 1)
    # bounding boxes closer than the largest gap allowed (gap_ratio × the larger box side)
    bgap = np.maximum(np.maximum(lo[None] - hi[:, None], lo[:, None] - hi[None]), 0).max(-1)
    near = bgap <= gap_ratio * 1.5 * np.minimum(size[:, None], size[None]) + 1.0     # w ≤ √2 · box side
    near_pairs = list(zip(*np.nonzero(np.triu(near, 1))))
    # the per-contour figures below only for contours of a near pair (the same values; most
    # contours of a frame have no neighbour, and these calls were most of this function's time)
    used = sorted({int(i) for pr in near_pairs for i in pr})
    cen = np.zeros((len(hulls), 2))
    areas, thin, polys = np.zeros(len(hulls)), np.zeros(len(hulls)), [None] * len(hulls)
    for j in used:
        h = hulls[j]
        mo = cv2.moments(h.astype(np.float32).reshape(-1, 1, 2))    # (n, 2) would be read as an image
        cen[j] = [mo["m10"] / mo["m00"], mo["m01"] / mo["m00"]] if mo["m00"] > 0 else h.mean(0)
        areas[j] = cv2.contourArea(contours[idx[j]])
        # a contour's own thickness: the short side of its minimum-area rectangle (+1 px for
        # the pixel squares), not its extent along u, which grows with the skew
        thin[j] = min(cv2.minAreaRect(h.astype(np.float32).reshape(-1, 1, 2))[1]) + 1.0
        polys[j] = MultiPoint(h).convex_hull     # a point or segment when degenerate
    pairs, gaps, relaxed = [], {}, set()
    for a, b in near_pairs:
        axes = _chain_axes(cen[a], cen[b])
        if axes is None:
            continue
        u, n = axes
        pa, pb = hulls[a] - cen[a], hulls[b] - cen[a]
        ua, ub, na, nb = pa @ u, pb @ u, pa @ n, pb @ n
        # hull vertices are pixel centres: +1 px for the extent of the pixel squares
        w_a, w_b = np.ptp(na) + 1.0, np.ptp(nb) + 1.0
        t_a, t_b = np.ptp(ua) + 1.0, np.ptp(ub) + 1.0
        overlap = min(na.max(), nb.max()) - max(na.min(), nb.min()) + 1.0
        # a cell cut short by the image border: both thin across the chain (cells, not
        # lamps' blobs), and the cut cell's other end lines up with its neighbour's
        cut = (clip[a] or clip[b]) and max(thin[a], thin[b]) <= border_clip * max(w_a, w_b)
        for c, nc, no in ((a, na, nb), (b, nb, na)):
            if cut and clip[c]:
                hc = hulls[c]
                on_b = (hc <= 0).any(1) | (hc[:, 0] >= shape[1] - 1) | (hc[:, 1] >= shape[0] - 1)
                at_max = nc[on_b].mean() > 0.5 * (nc.max() + nc.min())    # the border end of c along n
                free_c, free_o = (nc.min(), no.min()) if at_max else (nc.max(), no.max())
                cut = abs(free_c - free_o) <= (1.0 - align_min) * max(w_a, w_b)
        if not (overlap >= align_min * (min(w_a, w_b) if cut else max(w_a, w_b))
                and t_a <= max_depth_ratio * w_a and t_b <= max_depth_ratio * w_b):
            continue
        # gap: distance between the hulls (pixel centres, so −1 px); not along u, since in
        # perspective the cells are skewed to the line between their centres
        g = max(polys[a].distance(polys[b]) - 1.0, 0.0)
        if g > gap_ratio * min(w_a, w_b):
            continue
        # the two cells and the blade shadow between them are one opening: they fill
        # ≥ min_fill of their joint hull (invariant to the skew of the cells against u)
        fill = (areas[a] + areas[b]) / max(MultiPoint(np.vstack([hulls[a], hulls[b]])).convex_hull.area, 1.0)
        if fill >= min_fill and g <= max_gap_depth * max(thin[a], thin[b]):
            pairs.append((idx[a], idx[b]))
            gaps[a, b] = gaps[b, a] = g
            if cut and overlap < align_min * max(w_a, w_b):
                relaxed.add((idx[a], idx[b]))       # only through the border rule: joins, never starts, a chain
    # a chain starts from saturated cells paired with each other; unsaturated contours
    # join only through a pair with a chain member (breadth first)
    chain = {i for p in pairs if peak[p[0]] and peak[p[1]] and p not in relaxed for i in p}
    grown = True
    while grown:
        grown = False
        for a, b in pairs:
            if (a in chain) != (b in chain):
                chain |= {a, b}
                grown = True
    out = [p for p in pairs if p[0] in chain and p[1] in chain]
    if end_gap_tol > 0 and out:
        more = _louvre_chain_ends(out, idx, hulls, cen, polys, gaps, near_pairs, align_min,
                                  max_depth_ratio, end_gap_tol)
        if ends is not None:
            ends += more
        else:
            out += more
    return out


def _louvre_chain_ends(chain_pairs, idx, hulls, cen, polys, gaps, near_pairs, align_min, max_depth_ratio,
                       end_gap_tol) -> list[tuple[int, int]]:
    """:func:`louvre_groups`' ``end_gap_tol`` step: pairs (contour indices) that extend the
    chains ``chain_pairs`` past an end cell by a contour at the chain's own blade gap."""
    pos = {i: j for j, i in enumerate(idx)}         # contour index -> hull index
    nbr: dict[int, set] = {}
    for a, b in chain_pairs:
        nbr.setdefault(pos[a], set()).add(pos[b])
        nbr.setdefault(pos[b], set()).add(pos[a])
    near: dict[int, set] = {}
    for a, b in near_pairs:
        near.setdefault(int(a), set()).add(int(b))
        near.setdefault(int(b), set()).add(int(a))
    added, grown = [], True
    while grown:
        grown = False
        for e in list(nbr):
            for p in list(nbr[e]):
                if (p, e) not in gaps:
                    continue
                axes = _chain_axes(cen[p], cen[e])
                if axes is None:
                    continue
                u, n = axes
                pe = hulls[e] - cen[e]
                ne, te = pe @ n, np.ptp(pe @ u) + 1.0
                for s in near.get(e, ()):
                    if s in nbr or (cen[s] - cen[e]) @ u <= 0:     # in a chain / not beyond e
                        continue
                    g = max(polys[e].distance(polys[s]) - 1.0, 0.0)
                    if abs(g - gaps[p, e]) > end_gap_tol * gaps[p, e] + 1.0:
                        continue
                    ps = hulls[s] - cen[e]
                    ns = ps @ n
                    overlap = min(ne.max(), ns.max()) - max(ne.min(), ns.min()) + 1.0
                    if overlap < align_min * (np.ptp(ns) + 1.0) or np.ptp(ps @ u) + 1.0 > max_depth_ratio * te + 1.0:
                        continue
                    nbr[s] = {e}
                    nbr[e].add(s)
                    gaps[e, s] = gaps[s, e] = g
                    added.append((idx[e], idx[s]))
                    grown = True
    return added


def find_blobs(mask: np.ndarray, opening_kernel: int = 3, merge_distance_px: float = 6,
               peak_mask: np.ndarray | None = None, thin_max_width_px: float = 0.0,
               thin_min_aspect: float = 4.0, thin_min_area_px: float = 20.0,
               louvre: dict[str, float] | None = None) -> list[dict[str, Any]]:
    """Opening, contours and merging of adjacent contours (paper §3.2.1).

    Contours whose pixels are within ``merge_distance_px`` of each other are
    grouped (connected components of the mask dilated by a disc of that diameter:
    cheaper than pairwise contour distances and the same grouping), and each
    group becomes one blob whose outline is the convex hull of its contours.

    ``peak_mask`` (optional, same shape): a contour whose region contains no pixel
    of it has no saturated core (region iii of the histogram, "centres of light
    sources"); such contours are grouped only among themselves, so a lit but
    unsaturated surface next to a lamp (its housing side, a louvre's rim outside
    the emitter) is not merged into the lamp's blob, and they give blobs with
    ``peak = False``. Without ``peak_mask`` every blob has ``peak = True``.

    ``thin_max_width_px`` > 0: components of the un-opened mask that are thin,
    elongated and saturated (:func:`thin_saturated_components`) are restored whole
    after the opening (far lamps at grazing elevation).

    ``louvre`` (optional): keyword arguments of :func:`louvre_groups`; saturated
    contours that it pairs as neighbouring cells of a louvre join one group too,
    whatever their gap.

    Returns a list (ordered by bbox top, then left) of dicts: ``points`` (n, 2)
    float64 px, the corners of the member contours' boundary pixels (pixel
    centres at integer coordinates, so corners at ±0.5), ``area`` (px², summed
    ``cv2.contourArea``), ``bbox`` (x0, y0, x1, y1) px, ``peak`` (bool).
    """
    m = (np.asarray(mask) > 0).astype(np.uint8)
    # Work in the box of the mask's pixels, padded by more than the opening's and the merge
    # dilation's reach, origin even: the opening, the contours (offset back to frame px) and
    # the components are those of the whole frame (zeros outside the box; an even origin keeps
    # OpenCV's 2x2-block labelling order), at a fraction of the full-frame passes.
    bx, by, bw, bh = cv2.boundingRect(m)
    if bw == 0 or bh == 0:
        return []
    pad = max(int(opening_kernel or 1), int(math.ceil(merge_distance_px or 0))) + 2
    H, W = m.shape
    rx0, ry0 = max(bx - pad, 0) & ~1, max(by - pad, 0) & ~1
    rx1, ry1 = min(bx + bw + pad, W), min(by + bh + pad, H)
    m = np.ascontiguousarray(m[ry0:ry1, rx0:rx1])
    if peak_mask is not None:
        peak_mask = np.asarray(peak_mask)[ry0:ry1, rx0:rx1]
    if opening_kernel and opening_kernel > 1:
        n = int(opening_kernel)
        # elliptic when odd (3: a cross), square when even (OpenCV's 2×2 "ellipse" is an L)
        ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE if n % 2 else cv2.MORPH_RECT, (n, n))
        # erosion, then dilation by the reflected element about the mirrored anchor:
        # with an even size cv2.MORPH_OPEN would shift the result by one pixel
        a = (n - 1) // 2
        opened = cv2.dilate(cv2.erode(m, ker, anchor=(a, a)), np.ascontiguousarray(ker[::-1, ::-1]),
                            anchor=(n - 1 - a, n - 1 - a))
        m = opened | thin_saturated_components(m, opened, peak_mask, float(thin_max_width_px),
                                               float(thin_min_aspect), float(thin_min_area_px))
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return []
    # the same contours in box coordinates (for the box's images below) and in frame px
    contours_box = contours
    contours = tuple(c + np.array([rx0, ry0], dtype=c.dtype) for c in contours_box)
    if peak_mask is not None:
        # regions (8-connected, like the contours) that hold a peak pixel
        n_lab, regions = cv2.connectedComponents(m, connectivity=8)
        has_peak = np.zeros(n_lab, bool)
        has_peak[np.unique(regions[(np.asarray(peak_mask) > 0) & (m > 0)])] = True
        has_peak[0] = False
        peak = [bool(has_peak[regions[c[0, 0, 1], c[0, 0, 0]]]) for c in contours_box]
    else:
        peak = [True] * len(contours)
    if merge_distance_px and merge_distance_px > 0:
        d = int(math.ceil(merge_distance_px))
        ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * (d // 2) + 1,) * 2)
        group = [None] * len(contours)
        for flag in (True, False):      # peak and peak-less contours are grouped separately
            idx = [i for i, pk in enumerate(peak) if pk == flag]
            if not idx:
                continue
            sub = np.zeros_like(m)
            cv2.drawContours(sub, [contours_box[i] for i in idx], -1, 1, cv2.FILLED)
            _, labels = cv2.connectedComponents(cv2.dilate(sub & m, ker))
            for i in idx:
                c = contours_box[i]
                group[i] = (flag, int(labels[c[0, 0, 1], c[0, 0, 0]]))
    else:
        group = [(pk, i) for i, pk in enumerate(peak)]
    if louvre is not None:
        ends: list = []
        pairs = louvre_groups(contours, peak, **louvre, shape=(H, W), ends=ends)     # frame px, as the contours
        # a sliver at a chain's end (louvre_groups' end_gap_tol) joins the chain's group but is
        # left out of its outline: thresholded in part, it would skew the chain's hull (r40
        # frame 221: model_4 reprojection 1.4 -> 9.7 px); it no longer makes a blob of its own
        absorbed = {s for _, s in ends}
        pairs = pairs + ends
        if pairs:
            # union of the distance groups and the louvre pairs (scipy's connected components)
            from scipy.sparse import coo_matrix
            from scipy.sparse.csgraph import connected_components
            keys = {g: k for k, g in enumerate(sorted(set(group)))}
            gi = np.array([keys[g] for g in group])
            a, b = np.array(pairs).T
            adj = coo_matrix((np.ones(len(a)), (gi[a], gi[b])), shape=(len(keys), len(keys)))
            _, comp = connected_components(adj, directed=False)
            comp_peak = np.zeros(comp.max() + 1, bool)
            for g in group:
                comp_peak[comp[keys[g]]] |= g[0]
            group = [(bool(comp_peak[comp[keys[g]]]), int(comp[keys[g]])) for g in group]
    else:
        absorbed = set()
    blobs = []
    for g in sorted(set(group)):
        members = [c for i, (c, gi) in enumerate(zip(contours, group)) if gi == g and i not in absorbed]
        if not members:
            continue
        centres = np.concatenate([c.reshape(-1, 2) for c in members]).astype(float)
        x, y, w, h = cv2.boundingRect(centres.astype(np.int32))
        # The outline of the blob's pixel *squares*, not of their centres, which lie
        # half a pixel inside the thresholded region (a 0.5 px inward bias per edge).
        pts = (centres[:, None, :] + PIXEL_CORNERS[None]).reshape(-1, 2)
        blobs.append({"points": pts, "n_contours": len(members),
                      "area": float(sum(cv2.contourArea(c) for c in members)),
                      "bbox": (int(x), int(y), int(x + w), int(y + h)),
                      "peak": bool(g[0]), "contours": members})
    blobs.sort(key=lambda b: (b["bbox"][1], b["bbox"][0]))
    return blobs


def split_by_cores(blobs: list[dict[str, Any]], peak_mask: np.ndarray, core_level: float, max_fill: float,
                   find_kwargs: dict[str, Any]) -> list[dict[str, Any]]:
    """Saturated blobs that are mostly not saturated, with the blobs of their saturated cores attached.

    Used when the frame's ``T_U`` lies below ``peak_min_level`` (a bump of lit surfaces in
    the histogram's region ii: lit ceiling panels, a white wall): the ``T_U`` blob of a
    lamp is then the lamp plus the lit surface around it, whose outline is not the
    emitter. A lamp's emitter is saturated, so for a blob whose saturated-core pixels
    (``peak_mask``, ``≥ max(T_P, peak_min_level)``) cover less than ``max_fill`` of its
    region, the paper's steps (opening, contours, merge by hull, louvre cells:
    :func:`find_blobs` with ``find_kwargs``) are run on the core pixels within the region;
    the resulting blobs are attached as ``core_parts`` (the stage uses them in place of the
    blob when the blob itself gets no kept hypothesis: a louvred model_4 is mostly
    unsaturated too — lit reflector between the blades — but its ``T_U`` outline is its
    opening and fits). Each part carries ``level`` = ``core_level`` (the threshold its
    outline is at, for the sub-pixel refinement, step 5) and ``core_split`` = True.
    A blob that is mostly saturated, or whose cores the opening removes entirely
    (specks), gets none. Returns new dicts, same order.
    """
    out = []
    for b in blobs:
        members = b.get("contours")
        if not b["peak"] or members is None:
            out.append(b)
            continue
        x0, y0, x1, y1 = b["bbox"]
        # the blob's region (its member contours filled), cropped to its box + 1 px of zeros
        region = np.zeros((y1 - y0 + 2, x1 - x0 + 2), np.uint8)
        cv2.drawContours(region, [c - np.array([x0 - 1, y0 - 1]) for c in members], -1, 1, cv2.FILLED)
        core = region & _crop_padded(peak_mask, x0 - 1, y0 - 1, region.shape)
        n_region = int(region.sum())
        if n_region == 0 or core.sum() >= max_fill * n_region:
            out.append(b)
            continue
        parts = find_blobs(core * 255, **find_kwargs)
        for nb in parts:
            nb["points"] = nb["points"] + (x0 - 1, y0 - 1)
            bx0, by0, bx1, by1 = nb["bbox"]
            nb["bbox"] = (bx0 + x0 - 1, by0 + y0 - 1, bx1 + x0 - 1, by1 + y0 - 1)
            nb["contours"] = [c + np.array([x0 - 1, y0 - 1], dtype=c.dtype) for c in nb["contours"]]
            nb["level"] = float(core_level)
            nb["core_split"] = True
        out.append({**b, "core_parts": parts} if parts else b)
    return out


def _crop_padded(img: np.ndarray, x0: int, y0: int, shape: tuple[int, int]) -> np.ndarray:
    """``img[y0:y0+h, x0:x0+w] > 0`` as uint8, zero where the window leaves the image."""
    h, w = shape
    H, W = img.shape[:2]
    out = np.zeros((h, w), np.uint8)
    ya, xa, yb, xb = max(y0, 0), max(x0, 0), min(y0 + h, H), min(x0 + w, W)
    if yb > ya and xb > xa:
        out[ya - y0:yb - y0, xa - x0:xb - x0] = np.asarray(img[ya:yb, xa:xb]) > 0
    return out


# --------------------------------------------------------------------------- poses
def _roll_rows(a: np.ndarray, s: int) -> np.ndarray:
    """``np.roll(a, -s, axis=0)`` (row ``i`` of the result is row ``i + s``): the same array, without
    np.roll's overhead (~8 µs a call, ~100 calls per frame on 4-row polygons)."""
    n = len(a)
    if n == 0:
        return a.copy()
    s %= n
    return np.concatenate((a[s:], a[:s]))


def order_like_emitter(poly_px: np.ndarray) -> np.ndarray:
    """Order an image polygon like a projected emitter seen from below.

    The emitter corners are counter-clockwise seen from +z_O (from below); seen
    by a camera below the lamp their projection has a negative shoelace area in
    (u, v) pixel axes (v down). The polygon is reversed if needed.
    """
    p = np.asarray(poly_px, float)
    return p[::-1].copy() if signed_area(p) > 0 else p.copy()


def truncated_by_border(poly_px: np.ndarray, width: int, height: int, margin_px: float,
                        min_side_ratio: float = 0.5) -> bool:
    """True when the polygon is cut by the image border along one of its long sides.

    A side is on the border when both its end points are within ``margin_px`` of
    the same image edge (pixel-square outline: edges at −0.5 and W−0.5 / H−0.5).
    The blob counts as truncated only if such a side is at least ``min_side_ratio``
    of the polygon's longest side: a linear lamp leaving the image at its short
    end keeps a trustworthy long axis (and must be found while ≥ 90 % visible),
    whereas a bright area cut along its length (windows of a far wall at the
    bottom edge) has no trustworthy shape. A corner merely touching is not a cut.
    """
    p = np.asarray(poly_px, float)
    q = _roll_rows(p, 1)
    side = np.linalg.norm(q - p, axis=1)
    lo, hi_x, hi_y = -0.5 + margin_px, width - 0.5 - margin_px, height - 0.5 - margin_px
    on_border = (((p[:, 0] <= lo) & (q[:, 0] <= lo)) | ((p[:, 1] <= lo) & (q[:, 1] <= lo))
                 | ((p[:, 0] >= hi_x) & (q[:, 0] >= hi_x)) | ((p[:, 1] >= hi_y) & (q[:, 1] >= hi_y)))
    return bool(np.any(on_border & (side >= min_side_ratio * side.max())))


def border_cut_corners(poly_px: np.ndarray, width: int, height: int, margin_px: float) -> np.ndarray:
    """(k,) bool: the polygon's corners that end a side lying along the image border.

    Such a side (both ends within ``margin_px`` of the same image edge, as in
    :func:`truncated_by_border`) is where the image cuts the blob off, not an emitter
    side, so its end points are not emitter corners: the emitter goes on beyond them
    along the neighbouring sides (see :func:`solve_horizontal_emitter_pose`, ``cut``).
    """
    p = np.asarray(poly_px, float)
    q = _roll_rows(p, 1)
    lo, hi_x, hi_y = -0.5 + margin_px, width - 0.5 - margin_px, height - 0.5 - margin_px
    on = (((p[:, 0] <= lo) & (q[:, 0] <= lo)) | ((p[:, 1] <= lo) & (q[:, 1] <= lo))
          | ((p[:, 0] >= hi_x) & (q[:, 0] >= hi_x)) | ((p[:, 1] >= hi_y) & (q[:, 1] >= hi_y)))
    return on | _roll_rows(on, -1)          # side i joins corners i and i+1


def inside_fraction(T_C_O: np.ndarray, corners_O: np.ndarray, camera) -> float:
    """Fraction of the emitter's projected area (pinhole, distortion ignored: it is not
    defined far outside the image) that falls inside the image; 0 when behind the camera.

    A hypothesis of a blob cut by the border (:func:`border_cut_corners`) leaves the
    emitter's length beyond the border open, so every longer model fits too; the stage
    keeps it only if ≥ ``border_min_inside_frac`` of it is in view (a lamp the stage must
    find is ≥ 90 % visible)."""
    X = np.asarray(corners_O, float) @ T_C_O[:3, :3].T + T_C_O[:3, 3]
    if np.any(X[:, 2] <= 1e-6):
        return 0.0
    uv = X[:, :2] / X[:, 2:3] @ camera.K[:2, :2].T + camera.K[:2, 2]
    frac = _convex_inside_fraction(uv.tolist(), -0.5, -0.5, camera.width - 0.5, camera.height - 0.5)
    if frac is not None:
        return frac
    P = Polygon(uv).buffer(0)
    if P.area <= 0:
        return 0.0
    return float(P.intersection(shapely_box(-0.5, -0.5, camera.width - 0.5, camera.height - 0.5)).area / P.area)


def _convex_inside_fraction(pts: list, x0: float, y0: float, x1: float, y1: float) -> float | None:
    """Area fraction of a strictly convex polygon ``pts`` ([[u, v], …]) inside the box, by
    Sutherland–Hodgman clipping and the shoelace formula, in floats: what
    :func:`inside_fraction` computed with shapely (``buffer(0)``, ``intersection``: ~0.15 ms a call),
    to rounding (the fraction is only compared with ``border_min_inside_frac``). None when the
    polygon is not strictly convex (shapely decides then)."""
    k = len(pts)
    if k < 3:
        return None
    sign = 0.0
    for i in range(k):
        (ax, ay), (bx, by), (cx, cy) = pts[i], pts[(i + 1) % k], pts[(i + 2) % k]
        c = (bx - ax) * (cy - by) - (by - ay) * (cx - bx)
        if c == 0 or c * sign < 0:
            return None
        sign = c
    # the turns all have one sign, but a polygon can wind twice (a star): the angles must sum to 2π
    turn = 0.0
    for i in range(k):
        (ax, ay), (bx, by), (cx, cy) = pts[i], pts[(i + 1) % k], pts[(i + 2) % k]
        turn += math.atan2((bx - ax) * (cy - by) - (by - ay) * (cx - bx), (bx - ax) * (cx - bx) + (by - ay) * (cy - by))
    if abs(abs(turn) - 2 * math.pi) > 1e-6:
        return None

    def area(q):
        return 0.5 * abs(sum(q[i][0] * q[(i + 1) % len(q)][1] - q[(i + 1) % len(q)][0] * q[i][1]
                             for i in range(len(q))))
    a0 = area(pts)
    if a0 <= 0:
        return None
    q = [tuple(p) for p in pts]
    for axis, lim, keep_below in ((0, x0, False), (0, x1, True), (1, y0, False), (1, y1, True)):
        out = []
        for i in range(len(q)):
            p, r = q[i], q[(i + 1) % len(q)]
            p_in = p[axis] <= lim if keep_below else p[axis] >= lim
            r_in = r[axis] <= lim if keep_below else r[axis] >= lim
            if p_in:
                out.append(p)
            if p_in != r_in:
                f = (lim - p[axis]) / (r[axis] - p[axis])
                c = (lim, p[1] + f * (r[1] - p[1])) if axis == 0 else (p[0] + f * (r[0] - p[0]), lim)
                out.append(c)
        q = out
        if len(q) < 3:
            return 0.0
    return area(q) / a0


def correspondence_shifts(model, k: int) -> list[int]:
    """Representative cyclic shifts ``s`` (emitter corner j ↔ image corner j+s) of a model.

    One per orbit of the cyclic-shift symmetries in ``model.emitter_symmetries``
    (all shifts for ``emitter_kind == "circle"``); non-cyclic permutations are
    ignored (they would show the emitter from above).
    """
    if getattr(model, "emitter_kind", "polygon") == "circle":
        return [0]
    base = np.arange(k)
    rots = {0}
    for perm in getattr(model, "emitter_symmetries", None) or []:
        perm = np.asarray(perm, int)
        for r in range(k):
            if len(perm) == k and np.array_equal(perm, (base + r) % k):
                rots.add(r)
    seen: set[int] = set()
    reps = []
    for s in range(k):
        if s in seen:
            continue
        reps.append(s)
        seen.update((s - r) % k for r in rots)
    return reps


def pose_angles(T_C_O: np.ndarray) -> tuple[float, float, float]:
    """``(distance_m, roll_deg, tilt_deg)`` of a lamp pose ``T_C_O`` (definitions in the module docstring)."""
    R, t = T_C_O[:3, :3], T_C_O[:3, 3]
    dist = float(np.linalg.norm(t))
    n = R[:, 2]
    ray = t / dist if dist > 0 else np.array([0.0, 0.0, 1.0])
    # min/max on the float, not np.clip (the same value, NaN included; np.clip's overhead on a scalar)
    tilt = math.degrees(math.asin(min(max(float(-n @ ray), -1.0), 1.0)))
    roll = math.degrees(math.atan2(float(n[0]), float(n[1])))
    return dist, roll, tilt


def off_axis_deg(T_C_O: np.ndarray) -> float:
    """Angle (deg) between the lamp's emission direction reversed (−n) and the optical axis +z_C."""
    return math.degrees(math.acos(min(max(-float(T_C_O[2, 2]), -1.0), 1.0)))


def _pose(rvec, tvec) -> np.ndarray:
    """4×4 ``T_C_O`` from OpenCV's (rvec, tvec); ``cv2.Rodrigues`` here because this
    runs thousands of times per frame and scipy's per-call overhead dominated."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))[0]
    T[:3, 3] = np.ravel(tvec)
    return T


def solve_emitter_pose(corners_O: np.ndarray, corners_px: np.ndarray,
                       camera) -> tuple[np.ndarray, float]:
    """PnP (iterative Levenberg–Marquardt) of emitter corners → (``T_C_O``, RMS reprojection px)."""
    obj = np.ascontiguousarray(corners_O, np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(corners_px, np.float64).reshape(-1, 1, 2)
    ok, rvec, tvec = cv2.solvePnP(obj, img, camera.K, camera.dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return np.full((4, 4), np.nan), float("inf")
    T = _pose(rvec, tvec)
    return T, reprojection_rms(T, corners_O, corners_px, camera)


def reprojection_rms(T_C_O: np.ndarray, corners_O: np.ndarray, corners_px: np.ndarray, camera) -> float:
    """RMS distance (px) between ``corners_px`` and the corners projected with ``T_C_O``."""
    proj = camera.project(T_C_O, corners_O)
    if len(proj) >= 8:      # numpy's pairwise summation
        return float(np.sqrt(np.mean(np.sum((proj - np.reshape(corners_px, (-1, 2))) ** 2, axis=1))))
    # np.sqrt(np.mean(np.sum(d ** 2, axis=1))) in floats, the same operations in the same order
    # (numpy sums < 8 elements left to right from 0): ~10 µs less on ~35 calls per frame
    acc = 0.0
    for (pu, pv), (cu, cv) in zip(proj.tolist(), np.reshape(corners_px, (-1, 2)).tolist()):
        du, dv = pu - cu, pv - cv
        acc += du * du + dv * dv
    return math.sqrt(acc / len(proj))


def solve_emitter_poses(corners_O: np.ndarray, corners_px: np.ndarray, camera,
                        method: str = "planar_lm") -> list[tuple[np.ndarray, float]]:
    """Pose hypotheses ``[(T_C_O, RMS px), …]`` of one corner correspondence.

    ``method="iterative"``: the paper's single ``SOLVEPNP_ITERATIVE`` (LM) solve.
    ``method="planar_lm"`` (default): both solutions of the planar pose ambiguity
    (``SOLVEPNP_IPPE``), each refined by Levenberg–Marquardt
    (``cv2.solvePnPRefineLM``, the same cost as the paper's). Why: a small or
    grazing emitter has two poses with nearly equal reprojection error, mirror
    images about the line of sight; the iterative solve returns either, and the
    wrong one has roll ≈ 180° and is filtered out. Measured with
    benchmarks/candidates.py (office, seed 101, 640×480, 40 frames): the
    iterative solve lost 13 of the 119 eligible lamp views to a flipped roll.
    """
    if method == "iterative":
        return [solve_emitter_pose(corners_O, corners_px, camera)]
    obj = np.ascontiguousarray(corners_O, np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(corners_px, np.float64).reshape(-1, 1, 2)
    try:
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, camera.K, camera.dist, flags=cv2.SOLVEPNP_IPPE)
    except cv2.error:
        n = 0
    if not n:
        return [solve_emitter_pose(corners_O, corners_px, camera)]
    out = []
    for rvec, tvec in zip(rvecs, tvecs):
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, camera.K, camera.dist, rvec.copy(), tvec.copy())
        T = _pose(rvec, tvec)
        out.append((T, reprojection_rms(T, corners_O, corners_px, camera)))
    return out


def solve_horizontal_emitter_pose(corners_O: np.ndarray, corners_px: np.ndarray, camera,
                                  R_W_C: np.ndarray, refine_below_px: float = np.inf,
                                  cut: np.ndarray | None = None, margin_px: float = 1.5
                                  ) -> tuple[np.ndarray, float] | None:
    """Pose of an emitter constrained to the world's horizontal plane, facing down.

    With the camera's rotation in the world known (frame poses, world z up), a
    ceiling emitter has only 4 unknowns (yaw and position) instead of 6. Each image
    corner's viewing ray, rotated into the world and scaled to unit height
    (``P_i = r_W / r_W,z``), is the emitter's footprint on the ceiling divided by
    its height ``h`` above the camera; the footprint is the model's corners turned
    by the yaw ψ and shifted. So ``P_i = (1/h)·R(ψ)·m_i + c/h`` — a 2-D similarity,
    solved in closed form (Umeyama, proper rotation only) from the model corners
    ``m_i = (x_i, −y_i)`` (``R_W_O = R_z(ψ)·diag(1, −1, −1)``: +z_O points down).
    Why: at grazing elevation the unconstrained planar PnP of a small emitter is
    ill-conditioned (its orientation off by 10–40°, its distance by up to 2×,
    measured with benchmarks/candidates.py); the constrained solution is not.
    The closed form is then refined by Levenberg–Marquardt of the 4 parameters on
    the image reprojection error, unless its error exceeds ``refine_below_px``
    (a wrong correspondence or a non-lamp shape; saves the refinement's cost).
    Returns ``(T_C_O, RMS reprojection px)``, or None when a ray points below the
    horizon or the fit is degenerate.

    ``cut`` (optional, (k,) bool, :func:`border_cut_corners`): corners where the image
    border cuts the emitter off. Not in the paper. Such a corner only bounds the visible
    part: the emitter's corner lies on the line of the polygon's other side through it,
    at or beyond the border. Its residual is its projection's distance to that line plus
    how far inside the image (beyond ``margin_px``) it falls — 2 residuals per corner
    like the others, but zero wherever the emitter runs out of the image along that side.
    The 4 horizontal-pose unknowns against the ≥ 2 whole corners and the lines keep the
    fit over-determined (an unconstrained 6-DOF fit of a cut polygon is not). Why: a lamp
    ≥ 90 % visible whose end leaves the image gave a polygon short of the emitter and a
    pose off by its cut (demo seed 202, frame 141, model_1 at 1.7 m: reprojection 6 px,
    world tilt 13.8°, rejected); one cut along its side was rejected outright
    (:func:`truncated_by_border`).
    """
    if cut is not None and np.any(cut):
        return _solve_horizontal_cut(corners_O, corners_px, camera, R_W_C, np.asarray(cut, bool), margin_px)
    img = np.ascontiguousarray(corners_px, np.float64).reshape(-1, 1, 2)
    xy = cv2.undistortPoints(img, camera.K, camera.dist).reshape(-1, 2)
    rays = np.column_stack([xy, np.ones(len(xy))]) @ np.asarray(R_W_C, float).T
    if np.any(rays[:, 2] <= 1e-6):
        return None
    P = rays[:, :2] / rays[:, 2:3]
    M = np.asarray(corners_O, float)[:, :2] * [1.0, -1.0]
    mu_P, mu_M = P.mean(0), M.mean(0)
    A, B = P - mu_P, M - mu_M
    var_M = float((B ** 2).sum())
    if var_M <= 0:
        return None
    U, S, Vt = np.linalg.svd(A.T @ B)
    D = np.diag([1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R2 = U @ D @ Vt
    sigma = float(np.trace(np.diag(S) @ D)) / var_M
    if not sigma > 0:
        return None
    h = 1.0 / sigma
    c = (mu_P - sigma * R2 @ mu_M) * h
    R_W_O = np.eye(3)
    R_W_O[:2, :2] = R2
    R_W_O = R_W_O @ np.diag([1.0, -1.0, -1.0])
    R_C_W = np.asarray(R_W_C, float).T

    def pose(x):        # x = (ψ, c_x, c_y, h): yaw and emitter centre relative to the camera, world axes
        cz, sz = math.cos(x[0]), math.sin(x[0])
        T = np.eye(4)
        T[:3, :3] = R_C_W @ np.array([[cz, sz, 0.0], [sz, -cz, 0.0], [0.0, 0.0, -1.0]])
        T[:3, 3] = R_C_W @ np.array([x[1], x[2], x[3]])
        return T

    x0 = np.array([math.atan2(R2[1, 0], R2[0, 0]), c[0], c[1], h])
    target = np.reshape(corners_px, (-1, 2))
    rms0 = reprojection_rms(pose(x0), corners_O, corners_px, camera)
    if not rms0 <= refine_below_px:
        return pose(x0), rms0
    # The similarity is least squares on the unit-height plane, where far corners weigh
    # more; Levenberg–Marquardt of the 4 parameters on the image reprojection error
    # (the cost the unconstrained PnP minimises) finishes it.
    rvec_CW = cv2.Rodrigues(np.ascontiguousarray(R_C_W))[0]
    m3 = np.asarray(corners_O, float)

    def points_W(x):    # emitter corners relative to the camera, world axes, and d/dψ
        cz, sz = math.cos(x[0]), math.sin(x[0])
        X = m3 @ np.array([[cz, sz, 0.0], [sz, -cz, 0.0], [0.0, 0.0, -1.0]]).T + x[1:4]
        dX = m3 @ np.array([[-sz, cz, 0.0], [cz, sz, 0.0], [0.0, 0.0, 0.0]]).T
        return X, dX

    def project(x):     # pixels and their Jacobian: projectPoints' d(uv)/d(tvec) is d(uv)/d(camera point)
        X, dX = points_W(x)
        uv, J = cv2.projectPoints(X.reshape(-1, 1, 3), rvec_CW, np.zeros(3), camera.K, camera.dist)
        dP = J[:, 3:6].reshape(-1, 2, 3) @ R_C_W              # d(uv_i)/d(X_i), (k, 2, 3)
        jac = np.concatenate([np.einsum("kab,kb->ka", dP, dX)[..., None], dP], axis=2)
        return uv.reshape(-1, 2), jac.reshape(-1, 4)

    project = _last_value(project)      # MINPACK asks for the Jacobian where it last evaluated
    x = _lm(lambda x: (project(x)[0] - target).ravel(), x0, lambda x: project(x)[1].copy(),
            np.array([0.1, 0.1 * h, 0.1 * h, 0.1 * h]), 40)
    T = pose(x)
    rms = reprojection_rms(T, corners_O, corners_px, camera)
    return (T, rms) if x[3] > 0 and rms <= rms0 else (pose(x0), rms0)


def _last_value(f):
    """``f`` (a pure function of a float array) remembering its last argument and result: MINPACK
    evaluates the residuals at a point, then the Jacobian at the same point; where both come
    from one computation (:func:`solve_horizontal_emitter_pose`) it is done once. Same values."""
    last: list = [None, None]

    def g(x):
        key = np.asarray(x, float).tobytes()
        if last[0] != key:
            last[0], last[1] = key, f(x)
        return last[1]
    return g


def _lm(fun, x0: np.ndarray, jac, x_scale: np.ndarray, max_nfev: int) -> np.ndarray:
    """``scipy.optimize.least_squares(fun, x0, jac=jac, method="lm", x_scale=x_scale,
    max_nfev=max_nfev).x``, bit for bit, without its wrapper.

    ``least_squares(method="lm")`` hands MINPACK's ``lmder`` (``ftol = xtol = gtol = 1e-8``,
    ``factor = 100``, ``diag = 1 / x_scale``) the residuals and Jacobian through its
    ``VectorFunction`` bookkeeping, and evaluates both once more at the start and the end;
    for these 4-parameter fits (tens per frame) that overhead was about twice the
    minimisation (cProfile, 20 lab + 20 office frames: 3.7 s in ``least_squares`` of which
    2.3 s in ``lmder``). The same MINPACK call (scipy's private ``_minpack._lmder``, as
    ``least_squares`` and ``leastsq`` use it) with the same arguments returns the same
    ``x`` (tests/test_candidates.py checks it against ``least_squares``).
    """
    from scipy.optimize import _minpack

    x0 = np.atleast_1d(np.asarray(x0, float)).astype(float)
    f0 = np.atleast_1d(fun(x0))
    if not np.all(np.isfinite(f0)):
        raise ValueError("Residuals are not finite in the initial point.")
    x, _, _ = _minpack._lmder(lambda x: np.atleast_1d(fun(x)), lambda x: np.atleast_2d(jac(x)), x0.copy(), (),
                              True, False, 1e-8, 1e-8, 1e-8, int(max_nfev), 100.0,
                              1.0 / np.asarray(x_scale, float))
    return x


def _lm_2point(fun, x0: np.ndarray, x_scale: np.ndarray, max_nfev: int) -> np.ndarray:
    """``scipy.optimize.least_squares(fun, x0, method="lm", x_scale=x_scale, max_nfev=max_nfev).x``
    (the default 2-point finite-difference Jacobian), bit for bit, without its wrapper: MINPACK's
    ``lmder`` (:func:`_lm`) with the Jacobian that scipy's ``VectorFunction`` hands it —
    ``approx_derivative(fun, x, method="2-point", f0=fun(x))``, unbounded: steps
    ``h = √eps · sign(x) · max(1, |x|)`` (sign +1 at 0), columns ``(fun(x + h_i e_i) − f0) / dx_i``
    with ``dx_i = (x_i + h_i) − x_i``, written out with the same operations — where ``f0`` is
    taken from the last residual evaluation when MINPACK asks at the same point (the same value;
    scipy caches it too). The wrapper's and approx_derivative's bookkeeping cost more than the
    fits of :func:`refine_recessed_pose` themselves (tests/test_candidates.py checks this
    against ``least_squares``)."""
    rstep = np.finfo(np.float64).eps ** 0.5
    last: list = [None, None]

    def f(x):
        r = np.atleast_1d(fun(x))
        last[0], last[1] = np.array(x, float), r
        return r

    def jac(x):
        x = np.array(x, float)
        f0 = last[1] if last[0] is not None and np.array_equal(last[0], x) else np.atleast_1d(fun(x))
        h = rstep * ((x >= 0).astype(float) * 2 - 1) * np.maximum(1.0, np.abs(x))
        J_T = np.empty((x.size, f0.size))
        for i in range(x.size):
            x1 = x.copy()
            x1[i] = x[i] + h[i]
            J_T[i] = (np.atleast_1d(fun(x1)) - f0) / ((x[i] + h[i]) - x[i])
        return J_T.T
    return _lm(f, x0, jac, x_scale, max_nfev)


def _horizontal_pose(R_C_W: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``T_C_O`` of a horizontal emitter facing down: ``x = (ψ, c_x, c_y, h)``, yaw and the
    emitter centre relative to the camera in world axes (:func:`solve_horizontal_emitter_pose`)."""
    cz, sz = math.cos(x[0]), math.sin(x[0])
    T = np.eye(4)
    T[:3, :3] = R_C_W @ np.array([[cz, sz, 0.0], [sz, -cz, 0.0], [0.0, 0.0, -1.0]])
    T[:3, 3] = R_C_W @ np.array([x[1], x[2], x[3]])
    return T


def _solve_horizontal_cut(corners_O, corners_px, camera, R_W_C, cut, margin_px):
    """:func:`solve_horizontal_emitter_pose` of a polygon whose ``cut`` corners end at the image border."""
    img = np.reshape(np.asarray(corners_px, float), (-1, 2))
    k = len(img)
    whole = np.flatnonzero(~cut)
    if len(whole) < 2:
        return None
    # each cut corner: the line of its side towards a whole corner (that side is an emitter side)
    lines = []
    for j in np.flatnonzero(cut):
        nb = [n for n in ((j - 1) % k, (j + 1) % k) if not cut[n]]
        if nb:
            d = img[j] - img[nb[0]]
            L = float(np.hypot(*d))
            lines.append((j, img[nb[0]], np.array([-d[1], d[0]]) / L if L > 0 else None))
        else:
            lines.append((j, None, None))
    W, H = camera.width, camera.height
    R_C_W = np.asarray(R_W_C, float).T
    rvec_CW = cv2.Rodrigues(np.ascontiguousarray(R_C_W))[0]
    m3 = np.asarray(corners_O, float)
    n_whole = 2 * len(whole)

    def fun_jac(x):     # residuals and their analytic Jacobian (projectPoints' d(uv)/d(tvec))
        cz, sz = math.cos(x[0]), math.sin(x[0])
        X = m3 @ np.array([[cz, sz, 0.0], [sz, -cz, 0.0], [0.0, 0.0, -1.0]]).T + x[1:4]
        if np.any(X @ R_C_W[2] <= 1e-6):
            return np.full(2 * k, 1e3), np.zeros((2 * k, 4))
        dX = m3 @ np.array([[-sz, cz, 0.0], [cz, sz, 0.0], [0.0, 0.0, 0.0]]).T
        uv, J = cv2.projectPoints(X.reshape(-1, 1, 3), rvec_CW, np.zeros(3), camera.K, camera.dist)
        uv = uv.reshape(-1, 2)
        dP = J[:, 3:6].reshape(-1, 2, 3) @ R_C_W
        jac = np.concatenate([np.einsum("kab,kb->ka", dP, dX)[..., None], dP], axis=2)   # (k, 2, 4)
        # the whole corners' rows as one slice, the cut corners' two rows each (same values as
        # appending row by row)
        r, jr = np.zeros(2 * k), np.zeros((2 * k, 4))
        r[:n_whole] = (uv[whole] - img[whole]).ravel()
        jr[:n_whole] = jac[whole].reshape(-1, 4)
        row = n_whole
        for j, a, n in lines:
            u, v = float(uv[j, 0]), float(uv[j, 1])
            if n is not None:
                r[row] = float((uv[j] - a) @ n)
                jr[row] = n @ jac[j]
            # the nearest image edge: min() over (distance, axis, sign) by distance, first on ties
            dist_in, axis, sgn = u + 0.5, 0, 1.0
            for d_e, ax_e, s_e in ((W - 0.5 - u, 0, -1.0), (v + 0.5, 1, 1.0), (H - 0.5 - v, 1, -1.0)):
                if d_e < dist_in:
                    dist_in, axis, sgn = d_e, ax_e, s_e
            if dist_in - margin_px > 0:
                r[row + 1] = dist_in - margin_px
                jr[row + 1] = sgn * jac[j, axis]
            row += 2
        return r, jr

    fun_jac = _last_value(fun_jac)      # MINPACK asks for the Jacobian where it last evaluated

    def res(x):
        return fun_jac(x)[0].copy()

    # start: the closed form on every corner (the cut ones short of the emitter), as for whole polygons
    g = solve_horizontal_emitter_pose(corners_O, img, camera, R_W_C, refine_below_px=-1.0)
    if g is None:
        return None
    T0 = g[0]
    t_W = R_W_C @ T0[:3, 3]
    xO_W = R_W_C @ T0[:3, 0]
    x0 = np.array([math.atan2(xO_W[1], xO_W[0]), t_W[0], t_W[1], t_W[2]])
    h = max(abs(x0[3]), 0.1)
    x = _lm(res, x0, lambda x: fun_jac(x)[1].copy(), np.array([0.1, 0.1 * h, 0.1 * h, 0.1 * h]), 60)
    if not x[3] > 0:
        return None
    T = _horizontal_pose(R_C_W, x)
    return T, float(np.sqrt(np.sum(res(x) ** 2) / k))


def filter_reasons(distance: float, roll: float, tilt: float, reproj: float, tz: float,
                   params: dict[str, Any], off_axis: float = 90.0,
                   world_tilt: float = float("nan")) -> list[str]:
    """Names of the filters a hypothesis fails (empty list = kept).

    ``off_axis`` (deg, :func:`off_axis_deg`): the roll test is skipped below
    ``params["roll_free_cone_deg"]``, where roll is undefined. ``world_tilt``
    (deg, :func:`world_tilt_deg`; NaN = the frame has no pose): fails
    ``world_tilt`` above ``params["world_tilt_max_deg"]`` (a negative value disables).
    """
    out = []
    if not tz > 0:
        out.append("behind_camera")
    if not reproj <= params["max_reproj_px"]:
        out.append("reproj")
    if not params["distance_min_m"] <= distance <= params["distance_max_m"]:
        out.append("distance")
    if not abs(roll) <= params["roll_max_deg"] and off_axis > params["roll_free_cone_deg"]:
        out.append("roll")
    if not params["tilt_min_deg"] <= tilt <= params["tilt_max_deg"]:
        out.append("tilt")
    wmax = float(params.get("world_tilt_max_deg", -1.0))
    if wmax >= 0 and np.isfinite(world_tilt) and world_tilt > wmax:
        out.append("world_tilt")
    return out


def camera_rotation_in_world(frame_poses, extrinsic=None) -> np.ndarray | None:
    """``R_W_C`` (3×3) of this frame, or None when the frame has no pose.

    ``frame_poses``: this frame's pose row(s) of the engine's ``frame_poses`` table
    (``tx … qw`` = ``T_W_D``); a 4×4 ``T_W_D`` array is accepted too. ``extrinsic``:
    ``T_D_C`` (None = identity). ``T_W_C = T_W_D · T_D_C`` (DESIGN §2; world z up).
    """
    if frame_poses is None:
        return None
    if isinstance(frame_poses, pd.DataFrame):
        # numpy, not dropna / drop_duplicates / poses_from_table on the 1-row table: the same
        # values at ~1/20 of the pandas overhead (closing note of issue 10)
        # the pose columns by position from one to_numpy (the same values as
        # frame_poses[list(POSE_COLUMNS)].to_numpy(float), without pandas' column selection, ~0.6 ms)
        cols = list(frame_poses.columns)
        tq = np.asarray(frame_poses.to_numpy()[:, [cols.index(c) for c in POSE_COLUMNS]], float)
        tq = tq[~np.isnan(tq).any(axis=1)]
        if not len(tq):
            return None
        if len(tq) > 1 and len(np.unique(tq, axis=0)) > 1:
            raise ValueError("candidates: frame_poses must hold this frame's pose only "
                             f"({len(tq)} different rows given)")
        T_W_D = np.eye(4)
        T_W_D[:3, :3] = Rotation.from_quat(tq[:1, 3:7]).as_matrix()[0]
        T_W_D[:3, 3] = tq[0, :3]
    else:
        T_W_D = np.asarray(frame_poses, float).reshape(4, 4)
        if not np.all(np.isfinite(T_W_D)):
            return None
    T_D_C = np.eye(4) if extrinsic is None else np.asarray(extrinsic, float).reshape(4, 4)
    return (T_W_D @ T_D_C)[:3, :3]


def world_tilt_deg(T_C_O: np.ndarray, R_W_C: np.ndarray | None) -> float:
    """Angle (deg) between the hypothesis' emission direction and the world's down
    direction −z_W: 0 for an emitter in a horizontal (ceiling) plane facing down,
    90 for a vertical pane (window, monitor), 180 facing up (a floor reflection).
    NaN without a camera pose."""
    if R_W_C is None:
        return float("nan")
    n_W = R_W_C @ T_C_O[:3, 2]
    return math.degrees(math.acos(min(max(-float(n_W[2]), -1.0), 1.0)))


# --------------------------------------------------------------------------- recessed emitters
_MESH_FACTS: dict[tuple, float] = {}


def mesh_fact(fn, model) -> float:
    """``fn(model)`` (:func:`emitter_recess_m`, :func:`emitter_lip_m`: mesh queries) once per
    model and mesh in a process, not once per frame."""
    m = getattr(model, "mesh", None)
    key = (fn.__name__, model.id, np.asarray(model.emitter_corners, float).tobytes(),
           None if m is None else (len(m.faces), float(np.asarray(m.vertices).sum())))
    if key not in _MESH_FACTS:
        _MESH_FACTS[key] = fn(model)
    return _MESH_FACTS[key]


def emitter_recess_m(model, grid_px: int = 160) -> float:
    """Depth (m) of a model's lit surface behind its emitter opening, from the catalogue mesh.

    The surface seen from straight below through the emitter polygon (inset by 5 %):
    a nearly orthographic depth render of the mesh (:func:`lampflow.render.zbuffer`,
    camera 20 m below, looking up +z_O → −z_O), median depth inside the polygon. 0 for a
    diffuser on the opening (models 1–3); the reflector behind model_4's louvres
    (40 mm: its blades are 2 mm thin from below and cover few pixels).
    """
    from lampflow.camera import Camera
    from lampflow.render import zbuffer
    em = np.asarray(model.emitter_corners, float)
    mesh = getattr(model, "mesh", None)
    if mesh is None or len(em) < 3:
        return 0.0
    c = em.mean(0)
    half = float(np.abs(em[:, :2] - c[:2]).max())
    dist = 20.0
    f = 0.5 * grid_px * dist / max(half, 1e-3)
    cam = Camera(K=np.array([[f, 0, grid_px / 2], [0, f, grid_px / 2], [0, 0, 1.0]]), width=grid_px, height=grid_px)
    # camera frame C: at c + dist·z_O (below the lamp), optical axis −z_O (up), x_C = x_O, y_C = −y_O
    R_C_O = np.diag([1.0, -1.0, -1.0])
    T_C_O = np.eye(4)
    T_C_O[:3, :3] = R_C_O
    T_C_O[:3, 3] = -R_C_O @ (c + [0.0, 0.0, dist])
    depth, _ = zbuffer(np.asarray(mesh.vertices), np.asarray(mesh.faces), cam, T_C_O, znear=1.0, zfar=2 * dist)
    poly = c[:2] + 0.95 * (em[:, :2] - c[:2])
    uv = cam.project_undistorted(np.c_[poly, np.zeros(len(poly))] @ R_C_O.T + T_C_O[:3, 3])
    inside = np.zeros(depth.shape, np.uint8)
    cv2.fillPoly(inside, [np.round(uv).astype(np.int32)], 1)
    d = depth[(inside > 0) & (depth > 0)]
    if not len(d):
        return 0.0
    return max(float(np.median(d)) - dist, 0.0)


def _pixels_undistorted(corners_px: np.ndarray, camera) -> np.ndarray:
    pts = np.ascontiguousarray(corners_px, np.float64).reshape(-1, 1, 2)
    return cv2.undistortPoints(pts, camera.K, camera.dist, P=camera.K).reshape(-1, 2)


def recessed_outline_px(T_C_O: np.ndarray, corners_O: np.ndarray, recess_m: float, camera,
                        undistorted: bool = False) -> np.ndarray | None:
    """Image corners (k, 2) of the lit part of an emitter recessed ``recess_m`` behind its opening.

    Seen through the opening (a convex polygon at z_O = 0, cavity walls perpendicular to
    it), the lit surface at z_O = −``recess_m`` is bounded along each side by the
    opening's edge when the camera is outside that side's line (the near wall hides the
    surface behind it) and by the recessed surface's own edge when it is inside (the far
    wall's face is seen between them); both lines coincide on the side's plane, so the
    outline is continuous in the pose. Corner j is where the image lines of sides j−1 and
    j meet. None when a side point is behind the camera.
    """
    P = np.asarray(corners_O, float)
    k = len(P)
    R, t = T_C_O[:3, :3], T_C_O[:3, 3]
    c_O = -R.T @ t
    # explicit arithmetic instead of np.cross / np.roll: called ~100 times per LM fit
    ax, ay = P[:, 0], P[:, 1]
    nxt = np.r_[1:k, 0]
    bx, by = ax[nxt], ay[nxt]
    mx, my = by - ay, ax - bx                          # normal of each side, turned outwards
    sgn = np.where(mx * (ax - ax.mean()) + my * (ay - ay.mean()) < 0, -1.0, 1.0)
    mx, my = mx * sgn, my * sgn
    z = np.where((c_O[0] - ax) * mx + (c_O[1] - ay) * my < 0, -recess_m, 0.0)
    X = np.stack([np.r_[ax, bx], np.r_[ay, by], np.r_[z, z]], axis=1) @ R.T + t
    if np.any(X[:, 2] <= 1e-6):
        return None
    u, v = X[:, 0] / X[:, 2], X[:, 1] / X[:, 2]
    u1, v1, u2, v2 = u[:k], v[:k], u[k:], v[k:]
    la, lb, lc = v1 - v2, u2 - u1, u1 * v2 - u2 * v1   # line through the side's two points
    pa, pb, pc = la[np.r_[k - 1, 0:k - 1]], lb[np.r_[k - 1, 0:k - 1]], lc[np.r_[k - 1, 0:k - 1]]
    q = np.stack([pb * lc - pc * lb, pc * la - pa * lc, pa * lb - pb * la], axis=1)   # corner j: sides j−1, j
    if np.any(np.abs(q[:, 2]) < 1e-12):
        return None
    xy = q[:, :2] / q[:, 2:3]
    if undistorted:
        return xy @ camera.K[:2, :2].T + camera.K[:2, 2]
    uv, _ = cv2.projectPoints(np.c_[xy, np.ones(k)].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), camera.K, camera.dist)
    return uv.reshape(-1, 2)


@numba.njit(cache=_NB_CACHE, nogil=True)
def _outline_corners_nb(X, k):
    """The element-wise tail of :func:`recessed_outline_px` (from the side points ``X`` (2k, 3) in
    the camera frame to the normalised corners (k, 2)), the same IEEE operations in the same
    order as its numpy expressions (so the same bits; the matrix products stay numpy's).
    Returns ``(ok, xy)``; ``ok`` False where that function returns None."""
    xy = np.empty((k, 2))
    for i in range(2 * k):
        if X[i, 2] <= 1e-6:
            return False, xy
    la, lb, lc = np.empty(k), np.empty(k), np.empty(k)
    for i in range(k):
        u1, v1 = X[i, 0] / X[i, 2], X[i, 1] / X[i, 2]
        u2, v2 = X[k + i, 0] / X[k + i, 2], X[k + i, 1] / X[k + i, 2]
        la[i], lb[i], lc[i] = v1 - v2, u2 - u1, u1 * v2 - u2 * v1
    q = np.empty((k, 3))
    for j in range(k):
        i = j - 1 if j > 0 else k - 1
        pa, pb, pc = la[i], lb[i], lc[i]
        q[j, 0] = pb * lc[j] - pc * lb[j]
        q[j, 1] = pc * la[j] - pa * lc[j]
        q[j, 2] = pa * lb[j] - pb * la[j]
    for j in range(k):
        if abs(q[j, 2]) < 1e-12:
            return False, xy
    for j in range(k):
        xy[j, 0] = q[j, 0] / q[j, 2]
        xy[j, 1] = q[j, 1] / q[j, 2]
    return True, xy


def _recessed_outline_fn(corners_O: np.ndarray, recess_m: float, camera):
    """:func:`recessed_outline_px` (``undistorted=True``) of a fixed emitter as a function of the pose
    alone, for the ~60 evaluations of one :func:`refine_recessed_pose`: the sides' geometry is
    computed once, the pose-dependent part with the same numpy products and the element-wise
    rest in :func:`_outline_corners_nb` — the same values, ~5x faster."""
    P = np.asarray(corners_O, float)
    k = len(P)
    ax, ay = P[:, 0], P[:, 1]
    nxt = np.r_[1:k, 0]
    bx, by = ax[nxt], ay[nxt]
    mx, my = by - ay, ax - bx
    sgn = np.where(mx * (ax - ax.mean()) + my * (ay - ay.mean()) < 0, -1.0, 1.0)
    mx, my = mx * sgn, my * sgn
    S = np.stack([np.r_[ax, bx], np.r_[ay, by], np.zeros(2 * k)], axis=1)

    def outline(T_C_O: np.ndarray) -> np.ndarray | None:
        R, t = T_C_O[:3, :3], T_C_O[:3, 3]
        c_O = -R.T @ t
        z = np.where((c_O[0] - ax) * mx + (c_O[1] - ay) * my < 0, -recess_m, 0.0)
        S[:k, 2] = z
        S[k:, 2] = z
        X = S @ R.T + t
        ok, xy = _outline_corners_nb(X, k)
        if not ok:
            return None
        return xy @ camera.K[:2, :2].T + camera.K[:2, 2]
    return outline


def refine_recessed_pose(T0: np.ndarray, corners_O: np.ndarray, corners_px: np.ndarray, recess_m: float,
                         camera) -> tuple[np.ndarray, float] | None:
    """Pose of a recessed emitter whose *lit outline* (:func:`recessed_outline_px`) fits ``corners_px``.

    Levenberg–Marquardt (scipy) of the 6 pose parameters from ``T0`` (a PnP pose of the
    outline taken as the opening), on the corner residuals in undistorted pixels.
    Returns ``(T_C_O, RMS px)`` or None when the outline cannot be formed.
    """
    obs = _pixels_undistorted(corners_px, camera)
    r0 = cv2.Rodrigues(np.ascontiguousarray(T0[:3, :3]))[0].ravel()
    x0 = np.r_[r0, T0[:3, 3]]

    def pose(x):
        return _pose(x[:3], x[3:])

    outline = _recessed_outline_fn(corners_O, recess_m, camera)     # = recessed_outline_px(·, undistorted=True)

    def res(x):
        q = outline(pose(x))
        return np.full(obs.size, 1e3) if q is None else (q - obs).ravel()

    if recessed_outline_px(T0, corners_O, recess_m, camera) is None:
        return None
    x = _lm_2point(res, x0, np.r_[[0.05] * 3, [0.05 * max(abs(T0[2, 3]), 0.1)] * 3],
                   20)       # ≈ 60 outline evaluations with the 2-point Jacobian
    T = pose(x)
    q = recessed_outline_px(T, corners_O, recess_m, camera)
    if q is None or not T[2, 3] > 0:
        return None
    return T, float(np.sqrt(np.mean(np.sum((q - np.reshape(corners_px, (-1, 2))) ** 2, axis=1))))


def _short_side_residuals(q: np.ndarray, obs: np.ndarray, side: int) -> tuple[np.ndarray, float]:
    """Corner residuals (2k,) of the observed polygon ``obs`` against the lit outline ``q`` when
    the observed side ``side`` (corners ``side``, ``side``+1) may stop short of the outline's:
    those two corners are held to the lines of their other sides (perpendicular residual) and
    only a corner *beyond* the outline's along that line counts (one-sided); the others as in
    :func:`refine_recessed_pose`. Also the shortfall: the larger of the two corners' distances
    short of the outline's corners, as a fraction of the adjacent sides' mean length."""
    k = len(q)
    r = q - obs
    a_s, b_s = side, (side + 1) % k
    short, lens = [], []
    for j, o in ((a_s, (a_s - 1) % k), (b_s, (b_s + 1) % k)):     # corner j, its other side's far corner o
        d = q[j] - q[o]
        n = float(np.hypot(d[0], d[1]))
        if n < 1e-9:
            return r.ravel(), np.inf
        d = d / n
        e = obs[j] - q[j]
        along = float(d @ e)                 # > 0: beyond the outline's corner (outside)
        r[j] = (-(d[1] * e[0] - d[0] * e[1]), max(along, 0.0))
        short.append(max(-along, 0.0))
        lens.append(n)
    return r.ravel(), max(short) / max(np.mean(lens), 1e-9)


def refine_recessed_short_side(T0: np.ndarray, corners_O: np.ndarray, corners_px: np.ndarray, recess_m: float,
                               camera, max_short: float) -> tuple[np.ndarray, float] | None:
    """:func:`refine_recessed_pose` for a louvre chain whose outline stops short of the lit area on
    one side (issue 5: near the blades' cut-off the thinnest cells fall below the threshold or are
    opened away, so the chain's last cell is not the lit area's edge): each side in turn may be
    short (:func:`_short_side_residuals`) — only the emitter's short sides (the blades lie across
    its long axis, so the chain ends across it) and only the one farther from the camera at the
    fitted pose (looking along the blades, the far cells are the thin ones) — by at most
    ``max_short`` of the adjacent sides' length, and its two corners short by similar amounts (the
    cells lie parallel to it: within a third of the shortfall + 1 px). With one side free the fit
    has 6 residuals for 6 pose parameters, so its RMS is ~0 whenever it converges: those guards and
    the pose filters are what reject a wrong fit, not the RMS (0.8 instead of 0.6 let wrong fits
    through on the r40 route: 24 false detections in model_4 openings against 21).
    Returns ``(T_C_O, RMS px of those residuals)`` of the best side, or None.
    Hand-written one-sided residual: neither OpenCV nor scipy fits a polygon that may lie inside
    a model's outline along one side only."""
    obs = _pixels_undistorted(corners_px, camera)
    k = len(obs)
    r0 = cv2.Rodrigues(np.ascontiguousarray(T0[:3, :3]))[0].ravel()
    x0 = np.r_[r0, T0[:3, 3]]

    def pose(x):
        return _pose(x[:3], x[3:])

    outline = _recessed_outline_fn(corners_O, recess_m, camera)
    if outline(T0) is None:
        return None
    P = np.asarray(corners_O, float)
    L = np.linalg.norm(np.roll(P, -1, axis=0) - P, axis=1)
    short_sides = [i for i in range(k) if L[i] < 0.75 * L.max()]

    def farthest(T):        # the short side farther from the camera (the sum of its corners' depths)
        z = (P @ T[:3, :3].T + T[:3, 3])[:, 2]
        return max(short_sides, key=lambda i: z[i] + z[(i + 1) % k])

    best = None
    first = farthest(T0)
    # the far side at the starting pose first, the other only if that fit fails a guard (the
    # fit may turn the pose over): on the r40 route ids 235/240 (233/238 with the first side
    # alone); the stage's time 1.29x without this fit (1.15x with the first side alone; s7h)
    for side in [first] + [i for i in short_sides if i != first]:
        if best is not None:
            break

        def res(x, side=side):
            q = outline(pose(x))
            return np.full(obs.size, 1e3) if q is None else _short_side_residuals(q, obs, side)[0]

        x = _lm_2point(res, x0, np.r_[[0.05] * 3, [0.05 * max(abs(T0[2, 3]), 0.1)] * 3], 20)
        T = pose(x)
        q = outline(T)
        if q is None or not T[2, 3] > 0:
            continue
        rr, frac = _short_side_residuals(q, obs, side)
        if not frac <= max_short:
            continue
        if farthest(T) != side:     # still the far side at the fitted pose
            continue
        # the two shortfalls alike (the chain's end cell parallel to the outline's side)
        d = [q[j] - obs[j] for j in (side, (side + 1) % k)]
        s2 = [float(np.hypot(*v)) for v in d]
        if abs(s2[0] - s2[1]) > max(s2) / 3.0 + 1.0:
            continue
        rms = float(np.sqrt(np.mean(np.sum(rr.reshape(-1, 2) ** 2, axis=1))))
        if best is None or rms < best[1]:
            best = (T, rms)
    return best


# --------------------------------------------------------------------------- bezel lips
def emitter_lip_m(model, band_m: float = 0.002) -> float:
    """Height (m) of the bezel lip that stands below a flush emitter's edge, from the catalogue mesh.

    The mesh vertices within ``band_m`` of the emitter polygon's outline (in x, y) that lie
    below the emitter plane (z_O > 0, towards the floor): the inner wall of the frame ring
    around the opening. Their largest z_O: 6 mm for models 1–2, 4 mm for model_3
    (scripts/make_catalogue_meshes.py), 0 without a mesh or a lip.
    """
    em = np.asarray(model.emitter_corners, float)
    mesh = getattr(model, "mesh", None)
    if mesh is None or len(em) < 3:
        return 0.0
    from shapely import distance, points
    V = np.asarray(mesh.vertices, float)
    below = V[V[:, 2] > 1e-6]
    if not len(below):
        return 0.0
    near = distance(Polygon(em[:, :2]).exterior, points(below[:, :2])) <= band_m
    return float(below[near, 2].max()) if near.any() else 0.0


def lip_emitter_corners(T_C_O: np.ndarray, corners_O: np.ndarray, corners_px: np.ndarray, lip_m: float,
                        camera) -> np.ndarray | None:
    """The emitter's image corners for a polygon that is its outline seen past a bezel lip.

    A lip of height ``lip_m`` below the emitter's edge hides the emitter's rim on each side
    the camera is beyond (outside that side's line): there the visible edge is the lip's
    bottom edge. That is the geometry of a recessed emitter (:func:`recessed_outline_px`)
    with the opening at z_O = ``lip_m`` and the emitter ``lip_m`` behind it (that function's
    frame shifted by ``lip_m`` along +z_O). Returns ``corners_px`` + (emitter corners − lit
    outline corners, both projected with ``T_C_O``), None when the outline cannot be formed.
    """
    T_lip = T_C_O.copy()
    T_lip[:3, 3] = T_C_O[:3, 3] + lip_m * T_C_O[:3, 2]      # T_C_O · translation(0, 0, lip_m)
    # the difference in undistorted px (pinhole, no cv2.projectPoints: the stage's hot path):
    # the shift is < 2 px, so the lens distortion changes it by a negligible fraction
    q = recessed_outline_px(T_lip, corners_O, lip_m, camera, undistorted=True)
    if q is None:
        return None
    X = np.asarray(corners_O, float) @ T_C_O[:3, :3].T + T_C_O[:3, 3]
    p = (X[:, :2] / X[:, 2:3]) @ camera.K[:2, :2].T + camera.K[:2, 2]
    return np.reshape(corners_px, (-1, 2)) + p - q


def refine_lip_pose(T0: np.ndarray, corners_O: np.ndarray, corners_px: np.ndarray, lip_m: float, camera,
                    iterations: int = 1) -> tuple[np.ndarray, float, np.ndarray] | None:
    """Pose of a flush emitter behind a bezel lip whose lit outline fits ``corners_px``.

    Fixed-point iteration from the PnP pose ``T0``: the polygon is corrected to the emitter's
    corners under the current pose (:func:`lip_emitter_corners`: a shift of the sides the
    camera is beyond by the lip's projected height, < 2 px) and the pose refined on it by
    OpenCV's LM (``cv2.solvePnPRefineLM``, as the PnP). The correction changes with the
    pose by a small fraction of itself (it is < 2 px; the pose moves the corners by about
    as much), so one iteration is enough (the difference to two in the closing note of
    issue 5); not an LM over the outline as :func:`refine_recessed_pose`: far cheaper.
    Returns ``(T_C_O, RMS px to the corrected corners, corrected corners (k, 2))`` or None.
    """
    obj = np.ascontiguousarray(corners_O, np.float64).reshape(-1, 1, 3)
    T = T0
    for _ in range(iterations):
        c = lip_emitter_corners(T, corners_O, corners_px, lip_m, camera)
        if c is None:
            return None
        rvec = cv2.Rodrigues(np.ascontiguousarray(T[:3, :3]))[0]
        rvec, tvec = cv2.solvePnPRefineLM(obj, np.ascontiguousarray(c, np.float64).reshape(-1, 1, 2), camera.K,
                                          camera.dist, rvec, np.ascontiguousarray(T[:3, 3], np.float64).reshape(3, 1))
        T = _pose(rvec, tvec)
        if not T[2, 3] > 0:
            return None
    c = lip_emitter_corners(T, corners_O, corners_px, lip_m, camera)
    if c is None:
        return None
    return T, reprojection_rms(T, corners_O, c, camera), c


def _lip_horizontal(g: tuple, corners_O: np.ndarray, corners_px: np.ndarray, lip_m: float, camera,
                    R_W_C: np.ndarray, refine_below_px: float, iterations: int = 1) -> tuple | None:
    """:func:`refine_lip_pose` for the horizontal-emitter pose (``gravity_pnp``): the polygon corrected
    for the lip under the current pose, :func:`solve_horizontal_emitter_pose` on it.
    Returns ``(T_C_O, RMS px, corrected corners)``, or ``g`` unchanged when a step fails."""
    T, c = g[0], None
    for _ in range(iterations):
        c = lip_emitter_corners(T, corners_O, corners_px, lip_m, camera)
        h = None if c is None else solve_horizontal_emitter_pose(corners_O, c, camera, R_W_C, refine_below_px)
        if h is None:
            return g
        T = h[0]
    c = lip_emitter_corners(T, corners_O, corners_px, lip_m, camera)
    return g if c is None else (T, reprojection_rms(T, corners_O, c, camera), c)


# --------------------------------------------------------------------------- stage
def _corners_json(p: np.ndarray) -> str:
    # json.dumps' own format (float repr, ", " separators) written out: ~4× faster, same string
    def f(x: float) -> str:
        x = round(x, 3)
        return repr(x) if math.isfinite(x) else ("NaN" if x != x else ("Infinity" if x > 0 else "-Infinity"))
    return "[" + ", ".join(f"[{f(u)}, {f(v)}]" for u, v in np.asarray(p, float).reshape(-1, 2).tolist()) + "]"


def detect_candidates(frame: np.ndarray, camera, catalogue, params: dict[str, Any],
                      frame_poses: pd.DataFrame | np.ndarray | None = None,
                      extrinsic: np.ndarray | None = None) -> dict[str, pd.DataFrame]:
    """Per-frame pose candidates (paper §3.2): blobs → polygons → PnP → filters.

    Parameters
    ----------
    frame : (H, W) uint8 greyscale frame.
    camera : :class:`lampflow.camera.Camera` (frame pixels; distortion honoured by PnP).
    catalogue : :class:`lampflow.catalogue.Catalogue`; uses each model's
        ``emitter_corners`` (k, 3) m in frame O, ``emitter_kind``, ``emitter_symmetries``.
    params : the stage's parameters (see pipeline.yaml; :data:`DEFAULT_PARAMS`).
    frame_poses : optional, this frame's row of the engine's ``frame_poses``
        (``T_W_D``; or a 4×4 array). With it, the world-tilt filter applies
        (:func:`world_tilt_deg`); without (None or no row), only the camera-frame filters.
    extrinsic : optional ``T_D_C`` (4×4), identity when None.

    Returns
    -------
    ``{"candidates": DataFrame}`` with the columns of the module docstring.
    """
    p = {**DEFAULT_PARAMS, **(params or {})}
    mask, peak, t_lower, t_upper, t_peak = bright_mask(frame, int(p["box_kernel"]), int(p["hist_smooth"]),
                                                  float(p["b_upper"]), float(p["b_lower"]),
                                                  int(p["peak_min_level"]))
    louvre = None if not p["louvre_merge"] else {
        "gap_ratio": float(p["louvre_gap_ratio"]), "align_min": float(p["louvre_align_min"]),
        "max_depth_ratio": float(p["louvre_max_depth_ratio"]),
        "max_gap_depth": float(p["louvre_max_gap_depth"]), "min_fill": float(p["louvre_min_fill"]),
        "end_gap_tol": float(p["louvre_end_gap_tol"]), "border_clip": float(p["louvre_border_clip"])}
    blobs = find_blobs(mask, int(p["opening_kernel"]), float(p["merge_distance_px"]),
                       peak if p["require_peak"] else None, float(p["thin_max_width_px"]),
                       float(p["thin_min_aspect"]), float(p["min_blob_area_px"]), louvre)
    core_level = max(t_peak, int(p["peak_min_level"]))
    if p["core_split"] and p["require_peak"] and t_upper < int(p["peak_min_level"]):
        # T_U in a bump of lit surfaces: blobs mostly unsaturated get their cores as alternatives
        blobs = split_by_cores(blobs, peak, core_level - 0.5, float(p["core_split_max_fill"]),
                               {"opening_kernel": int(p["opening_kernel"]),
                                "merge_distance_px": float(p["merge_distance_px"]),
                                "thin_max_width_px": float(p["thin_max_width_px"]),
                                "thin_min_aspect": float(p["thin_min_aspect"]),
                                "thin_min_area_px": float(p["min_blob_area_px"]), "louvre": louvre})
    H, W = np.shape(frame)[:2]
    smooth = (box_smooth(frame, int(p["box_kernel"]))
              if p["subpixel_corners"] or p["thin_outline_max_width_px"] > 0 else None)
    if p["thin_outline_max_width_px"] > 0:
        blobs = thin_blob_outlines(blobs, smooth, mask, t_upper - 0.5, float(p["subpixel_level"]),
                                   float(p["thin_outline_max_width_px"]), float(p["thin_outline_grow_px"]),
                                   min_aspect=float(p["thin_outline_min_aspect"]))
    R_W_C = camera_rotation_in_world(frame_poses, extrinsic)

    if p["border_margin_px"] >= 0 and p["border_complete_max_frac"] > 0:
        lo_b, hx_b, hy_b = -0.5 + p["border_margin_px"], W - 0.5 - p["border_margin_px"], H - 0.5 - p["border_margin_px"]

        def on_border(a, b) -> bool:    # a hull edge along one image edge: the blob goes on beyond it
            return bool((a[0] <= lo_b and b[0] <= lo_b) or (a[1] <= lo_b and b[1] <= lo_b)
                        or (a[0] >= hx_b and b[0] >= hx_b) or (a[1] >= hy_b and b[1] >= hy_b))
        cut_frac = float(p["border_complete_max_frac"])
    else:
        on_border, cut_frac = None, 0.0

    cut_pnp = R_W_C is not None and bool(p["border_pnp"]) and p["border_margin_px"] >= 0
    alt_ratio = float(p["polygon_alt_ratio"])
    models = list(catalogue.models.values())
    model_k = {m.id: len(np.asarray(m.emitter_corners)) for m in models}
    recess = {m.id: mesh_fact(emitter_recess_m, m) if p["recessed_emitters"] else 0.0 for m in models}
    lip = {m.id: mesh_fact(emitter_lip_m, m) if p["lip_emitters"] and recess[m.id] == 0 else 0.0 for m in models}
    model_shifts = {m.id: correspondence_shifts(m, model_k[m.id]) for m in models}
    ks = sorted({k for k in model_k.values() if k >= 4})
    nan_pose = {c: float("nan") for c in POSE_COLUMNS}
    def blob_rows(blob: dict[str, Any]) -> list[dict[str, Any]]:
        """The rows of one blob (without ``blob_id`` / ``hyp_id``): blob-only, or its hypotheses."""
        rows: list[dict[str, Any]] = []
        x0, y0, x1, y1 = blob["bbox"]
        base = {"blob_area_px": blob["area"], "bbox_x0": x0, "bbox_y0": y0,
                "bbox_x1": x1, "bbox_y1": y1, "t_lower": t_lower, "t_upper": t_upper}

        def blob_only(reason: str, poly: np.ndarray, k: int = 0) -> None:
            rows.append({**base, "model_id": "", "k": k,
                         "corners_px": _corners_json(poly), **nan_pose,
                         "distance_m": float("nan"), "roll_deg": float("nan"),
                         "tilt_deg": float("nan"), "world_tilt_deg": float("nan"), "reproj_px": float("nan"),
                         "kept": False, "reason": reason})

        if not ks:
            blob_only("no_model", fit_polygon(blob["points"], 3) if len(blob["points"]) >= 3 else blob["points"])
            return rows
        if blob["area"] < p["min_blob_area_px"]:
            blob_only("area", fit_polygon(blob["points"], ks[0]) if len(blob["points"]) >= 3 else blob["points"])
            return rows
        if not blob["peak"]:
            blob_only("no_peak", order_like_emitter(fit_polygon(blob["points"], ks[0])), ks[0])
            return rows
        level = blob.get("level", t_upper - 0.5)     # the threshold the blob's outline is at
        polys = {k: order_like_emitter(refine_corners(fit_polygon(blob["points"], k, is_cut=on_border,
                                                                  max_cut_frac=cut_frac), smooth,
                                                      level, blob["bbox"], p))
                 for k in ks}
        # corners where the image border cuts the blob: with a frame pose, solved by the
        # horizontal-emitter PnP that lets the emitter run on beyond the border
        cuts = ({k: border_cut_corners(polys[k], W, H, float(p["border_margin_px"])) for k in polys}
                if cut_pnp else {})
        if p["border_margin_px"] >= 0 and truncated_by_border(polys[ks[0]], W, H, p["border_margin_px"],
                                                                float(p["border_side_ratio"])):
            if not (cut_pnp and p["border_pnp_long_cuts"] and cuts[ks[0]].any()):
                blob_only("border", polys[ks[0]], len(polys[ks[0]]))
                return rows

        def solve_blob(polys, cuts) -> list[dict[str, Any]]:
            """Hypothesis rows (no ``hyp_id`` yet) of this blob for its fitted polygons ``polys``."""
            out: list[dict[str, Any]] = []
            p_blob = p
            if p["max_reproj_rel"] > 0:     # reprojection tolerance growing with the polygon's size
                q = polys[ks[0]]
                longest = float(np.max(np.linalg.norm(_roll_rows(q, 1) - q, axis=1)))
                p_blob = {**p, "max_reproj_px": max(float(p["max_reproj_px"]), float(p["max_reproj_rel"]) * longest)}
            solved: dict[tuple, tuple] = {}     # models with identical emitters share their PnP
            for model in models:
                k = model_k[model.id]
                if k not in polys or len(polys[k]) != k:
                    continue
                corners_O = np.asarray(model.emitter_corners, float)
                # the lit-outline fit only on blobs that are louvre chains (several cells): a
                # single-contour blob is a flush emitter or a recessed one seen too far away
                # to split, fitted as the opening (it costs ~8 ms per pose, ×4 per blob)
                rec = recess[model.id] if blob.get("n_contours", 1) >= int(p["recess_min_cells"]) else 0.0
                cut_k = cuts[k] if k in cuts and cuts[k].any() else None
                if cut_k is not None:
                    rec = 0.0
                # a flush emitter behind a bezel lip: the polygon is its outline seen past the lip
                lip_m = lip[model.id] if rec == 0 and cut_k is None else 0.0
                for s in model_shifts[model.id]:
                    img = _roll_rows(polys[k], s)     # emitter corner j ↔ image corner j+s
                    cache_key = (corners_O.tobytes(), rec, lip_m, s)
                    if cache_key not in solved:
                        # Of the pose solutions of this correspondence keep the one that
                        # passes the filters, else the one closest to the image.
                        best = None
                        if cut_k is not None:   # cut by the border: the horizontal-emitter fit only
                            g = solve_horizontal_emitter_pose(corners_O, img, camera, R_W_C,
                                                              cut=_roll_rows(cut_k, s),
                                                              margin_px=float(p["border_margin_px"]))
                            sols = [g] if g is not None else []
                        else:
                            sols = solve_emitter_poses(corners_O, img, camera, str(p["pnp_method"]))
                        if rec > 0:     # the polygon is the lit outline behind the opening: fit that
                            # (not from a pose whose opening is far off: a wrong correspondence or shape)
                            tol = 10.0 * float(p_blob["max_reproj_px"])
                            sols = [refine_recessed_pose(T, corners_O, img, rec, camera) or (T, e)
                                    if np.all(np.isfinite(T)) and e <= tol else (T, e) for T, e in sols]
                            short_frac = float(p["recess_short_side"])
                            if short_frac > 0:  # the chain may stop short of the lit area on one side
                                sols = [min((refine_recessed_short_side(T, corners_O, img, rec, camera, short_frac)
                                             or (T, e)), (T, e), key=lambda t: t[1]) if np.all(np.isfinite(T)) and e > float(p_blob["max_reproj_px"])
                                        and e <= float(p["recess_short_max_reproj"]) * float(p_blob["max_reproj_px"])
                                        else (T, e) for T, e in sols]
                        gravity = R_W_C is not None and p["gravity_pnp"] and cut_k is None
                        horizontal = False      # sols are the horizontal-emitter solve's
                        while sols:
                            for T, reproj in sols:
                                if not np.all(np.isfinite(T)):
                                    continue
                                dist, roll, tilt = pose_angles(T)
                                wtilt = world_tilt_deg(T, R_W_C)
                                reasons = filter_reasons(dist, roll, tilt, reproj, T[2, 3], p_blob, off_axis_deg(T),
                                                         wtilt)
                                if cut_k is not None and inside_fraction(T, corners_O, camera) \
                                        < float(p["border_min_inside_frac"]):
                                    reasons.append("border_cut")
                                c_lip = None
                                if lip_m > 0 and not reasons:
                                    # behind a bezel lip: the emitter's corners and their pose (refine_lip_pose);
                                    # only for poses that pass (the correction is < 2 px, and on every pose it
                                    # made lab + office 2.4x slower), and kept only if it still passes
                                    ref = (_lip_horizontal((T, reproj), corners_O, img, lip_m, camera, R_W_C,
                                                           4.0 * float(p_blob["max_reproj_px"])) if horizontal
                                           else refine_lip_pose(T, corners_O, img, lip_m, camera))
                                    if ref is not None and len(ref) == 3:
                                        d2, r2, t2 = pose_angles(ref[0])
                                        w2 = world_tilt_deg(ref[0], R_W_C)
                                        if not filter_reasons(d2, r2, t2, ref[1], ref[0][2, 3], p_blob,
                                                              off_axis_deg(ref[0]), w2):
                                            T, reproj, c_lip = ref
                                            dist, roll, tilt, wtilt = d2, r2, t2, w2
                                key = (bool(reasons), reproj)
                                if best is None or key < best[0]:
                                    best = (key, T, reproj, dist, roll, tilt, wtilt, reasons, c_lip)
                            sols = []
                            # no unconstrained pose passes: try the emitter horizontal (needs the frame's pose);
                            # not when even the 6-DOF fit misses the reprojection tolerance: the 4-DOF one
                            # cannot fit better (saves most calls on window panes)
                            if (gravity and (best is None or best[0][0])
                                    and (best is None or best[2] <= float(p_blob["max_reproj_px"]))):
                                gravity = False
                                g = solve_horizontal_emitter_pose(corners_O, img, camera, R_W_C,
                                                                  4.0 * float(p_blob["max_reproj_px"]))
                                if g is not None and rec > 0:
                                    g = refine_recessed_pose(g[0], corners_O, img, rec, camera) or g
                                sols = [g] if g is not None else []
                                horizontal = True
                        solved[cache_key] = best
                    best = solved[cache_key]
                    if best is None:
                        continue
                    _, T, reproj, dist, roll, tilt, wtilt, reasons, c_lip = best
                    # a recessed emitter's row gives its opening as the pose projects it, not the lit outline;
                    # a flush emitter behind a lip its corners corrected for the lip (refine_lip_pose)
                    corners = camera.project(T, corners_O) if rec > 0 else img if c_lip is None else c_lip
                    out.append({**base, "model_id": model.id, "k": k,
                                 "corners_px": _corners_json(corners), "_T": T,
                                 "distance_m": dist, "roll_deg": roll, "tilt_deg": tilt, "world_tilt_deg": wtilt,
                                 "reproj_px": reproj, "kept": not reasons, "reason": ";".join(reasons)})
            return out

        hyps = solve_blob(polys, cuts)
        if (alt_ratio > 0 and hyps and not any(h["kept"] for h in hyps)
                and any("reproj" in h["reason"] for h in hyps) and not any(c.any() for c in cuts.values())):
            # no hypothesis passes and some fail on reprojection: the polygon may not be the emitter;
            # Algorithm 1's near-tied last moves give the other polygons (step 5, polygon_alt_ratio)
            # of those that give a kept hypothesis, the one whose best kept hypothesis fits best
            alts = {k: polygon_alternatives(blob["points"], k, alt_ratio) for k in ks}
            best_alt = None
            for j in range(max((len(a) for a in alts.values()), default=0)):
                polys_j = {k: order_like_emitter(refine_corners(a[j], smooth, level, blob["bbox"], p))
                           if j < len(a) else polys[k] for k, a in alts.items()}
                hyps_j = solve_blob(polys_j, {})
                fit_j = min((h["reproj_px"] for h in hyps_j if h["kept"]), default=np.inf)
                if np.isfinite(fit_j) and (best_alt is None or fit_j < best_alt[0]):
                    best_alt = (fit_j, hyps_j)
            if best_alt is not None:
                hyps = best_alt[1]
        rows.extend(hyps)
        if not hyps:
            hull_poly = polys[ks[0]]
            blob_only("hull", hull_poly, len(hull_poly))
        return rows

    per_blob = []
    for blob in blobs:
        b_rows = blob_rows(blob)
        parts = blob.get("core_parts")
        if parts and not any(r["kept"] for r in b_rows):
            # no hypothesis of the lamp-plus-lit-surface blob passes: its saturated cores
            # are the blobs instead (split_by_cores)
            per_blob += [(part, blob_rows(part)) for part in parts]
        else:
            per_blob.append((blob, b_rows))
    per_blob.sort(key=lambda t: (t[0]["bbox"][1], t[0]["bbox"][0]))     # stable: find_blobs' order
    rows: list[dict[str, Any]] = []
    hyp_id = 0
    for blob_id, (_, b_rows) in enumerate(per_blob):
        for r in b_rows:
            if r["model_id"]:
                rows.append({**r, "blob_id": blob_id, "hyp_id": hyp_id})
                hyp_id += 1
            else:
                rows.append({**r, "blob_id": blob_id, "hyp_id": -1})

    _fill_pose_columns(rows)
    if not rows:
        df = pd.DataFrame({c: pd.Series(dtype=_dtype(c)) for c in COLUMNS})
        return {"candidates": df.astype({c: _dtype(c) for c in COLUMNS})}
    # column by column with the final dtypes: the same table as DataFrame(rows).astype(...),
    # without pandas inferring object columns first (~8 ms/frame; closing note of issue 10)
    # (the str columns built as such: the same column as Series(…, dtype=object).astype("str"), ~2.5x faster)
    df = pd.DataFrame({c: (np.array([r[c] for r in rows], dtype=_dtype(c)) if _dtype(c) != "str"
                           else pd.Series([str(r[c]) for r in rows], dtype="str")) for c in COLUMNS})
    return {"candidates": df}


def _fill_pose_columns(rows: list[dict[str, Any]]) -> None:
    """``tx … qw`` of every hypothesis row from its ``_T``, in one vectorized scipy call
    (same convention as :func:`lampflow.transforms.pose_to_tq`: scalar-last, qw ≥ 0)."""
    idx = [i for i, r in enumerate(rows) if "_T" in r]
    if not idx:
        return
    Ts = np.stack([rows[i].pop("_T") for i in idx])
    q = Rotation.from_matrix(Ts[:, :3, :3]).as_quat()
    q[q[:, 3] < 0] *= -1
    for i, t, qi in zip(idx, Ts[:, :3, 3], q):
        rows[i].update(zip(POSE_COLUMNS, map(float, np.concatenate([t, qi]))))


def _dtype(col: str) -> str:
    if col in ("blob_id", "hyp_id", "k", "bbox_x0", "bbox_y0", "bbox_x1", "bbox_y1", "t_lower", "t_upper"):
        return "int64"
    if col in ("model_id", "corners_px", "reason"):
        return "str"
    if col == "kept":
        return "bool"
    return "float64"

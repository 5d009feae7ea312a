"""Stage ``bim`` (global): the fused lamps into the building's gbXML (paper §3.6).

Inputs
------
lamps : DataFrame ``fusion.lamps`` (``lamp_id, model_id, tx..qw`` = ``T_W_O`` in metres,
    frame W = the building model frame, …).
building : the survey's gbXML as raw bytes (``source.building``), or None without one.
catalogue : ``lampflow.catalogue.Catalogue`` (metadata and mesh of each model).

Outputs
-------
gbxml : bytes, a complete gbXML document (UTF-8). With a building: the input document
    unchanged plus, per Space and lamp model, a root ``LightingSystem`` referenced from a
    new ``Lighting`` element of that Space (``lightingSystemIdRef``); lamps outside every
    Space get one unreferenced ``LightingSystem`` per model (the explicit "unassigned"
    list). Without a building: a gbXML holding only those unassigned LightingSystems,
    in Meters (still schema-valid).
assignments : DataFrame ``lamp_id, space_id, method, distance_m`` — ``method`` is
    ``inside`` (in the Space's boundary), ``tolerance`` (outside every boundary but within
    ``space_tolerance_m`` of this Space's: the gap between the finish shell and the wall)
    or ``unassigned`` (``space_id`` ''; ``distance_m`` to the nearest Space boundary, inf
    without a building).

What each LightingSystem says (catalogue meta, per luminaire unless noted): Manufacturer =
brand; NumberOfLamps = luminaires × lamps_per_luminaire; LumensPerLamp = lumens (per lamp);
Dimensions = dimensions_m (L, W, H of the body, in the document length unit); InputWatts =
luminaires × luminaire power (``luminaire_power_w``, else power_w × lamps_per_luminaire),
unit Watt; Lamp = lamp_type / technology; Luminaire = name, model id, mounting and the count;
Cost (PurchaseCost) = luminaires × cost_eur, Euros; ShellGeometry = one ClosedShell per
luminaire: its mesh bounding box (frame O) posed by its ``T_W_O``.

Bad building data raises :class:`lampflow.errors.InputError` (not XML, wrong namespace,
DOCTYPE/entities, unknown length unit). A Space without geometry is kept as it is and
receives no lamps (documented fallback). The stage checks every IDREF of its output itself.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from lampflow import gbxml
from lampflow.transforms import poses_from_table

ASSIGNMENT_COLUMNS = ["lamp_id", "space_id", "method", "distance_m"]


def _body_box_O(model) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of the luminaire body in frame O (m): ``dimensions_m`` [L, W, H] as the box
    x ∈ ±L/2, y ∈ ±W/2, z ∈ [−H, 0] (the body sits above the emitter, O's +z points down);
    else the mesh bounds (which include any suspension); else a 10 cm placeholder."""
    meta = getattr(model, "meta", {}) if model is not None else {}
    dims = meta.get("dimensions_m")
    if dims is not None and len(dims) >= 3:
        L, W, H = (float(v) for v in dims[:3])
        return np.array([-L / 2, -W / 2, -H]), np.array([L / 2, W / 2, 0.0])
    mesh = getattr(model, "mesh", None) if model is not None else None
    if mesh is not None and len(getattr(mesh, "vertices", [])):
        lo, hi = np.asarray(mesh.bounds, float)
        return lo, hi
    return np.array([-0.05, -0.05, -0.05]), np.array([0.05, 0.05, 0.0])


def _spec(model_id: str, model, space_id, boxes) -> gbxml.LightingSystemSpec:
    meta = dict(getattr(model, "meta", {}) or {})
    lpl = int(meta.get("lamps_per_luminaire") or 1)
    lum_power = meta.get("luminaire_power_w")
    if lum_power is None and meta.get("power_w") is not None:
        lum_power = float(meta["power_w"]) * lpl
    lamp_txt = meta.get("lamp_type") or meta.get("technology") or model_id
    if meta.get("lamp_type") and meta.get("technology"):
        lamp_txt = f"{meta['technology']} {meta['lamp_type']}"
    name = meta.get("name") or " ".join(str(meta[k]) for k in ("brand", "series") if meta.get(k))
    lum_txt = f"{name} [{model_id}]" if name else model_id
    if meta.get("mounting"):
        lum_txt += f", {meta['mounting']}"
    lum_txt += f", {len(boxes)} luminaire{'s' if len(boxes) != 1 else ''} (lampflow survey)"
    dims = meta.get("dimensions_m")
    return gbxml.LightingSystemSpec(
        model_id=model_id, space_id=space_id, boxes=boxes,
        manufacturer=meta.get("brand"), lamp=str(lamp_txt), luminaire=lum_txt,
        lamps_per_luminaire=lpl,
        power_w=float(lum_power) if lum_power is not None else None,
        lumens=float(meta["lumens"]) if meta.get("lumens") is not None else None,
        dimensions_m=[float(v) for v in dims] if dims is not None else None,
        cost_eur=float(meta["cost_eur"]) if meta.get("cost_eur") is not None else None)


def write_bim(lamps: pd.DataFrame, building: bytes | None, catalogue, params: dict) -> dict:
    """Stage function: assign lamps to Spaces and write the gbXML (module docstring).

    Parameters (``params``)
    -----------------------
    space_tolerance_m : how far (m) outside every Space boundary a lamp may be and still
        go to the nearest Space (method ``tolerance``).
    geometry : ``shell`` (prefer ShellGeometry, fall back to Surfaces) or ``surfaces``.
    """
    tol = float(params["space_tolerance_m"])
    prefer = str(params.get("geometry", "shell"))
    models = getattr(catalogue, "models", {}) or {}
    lamps = lamps.sort_values("lamp_id", kind="stable").reset_index(drop=True)
    T_W_O = poses_from_table(lamps) if len(lamps) else np.zeros((0, 4, 4))
    pts = T_W_O[:, :3, 3]

    if building is not None:
        tree = gbxml.parse_gbxml(building, "building")
        spaces = gbxml.read_spaces(tree, "building", prefer=prefer)
        assigned = gbxml.assign_points(pts, spaces, tol)
        before = set(gbxml.check_references(tree))
    else:
        tree = gbxml.lighting_only_document("Meters")
        assigned = [gbxml.Assignment("", "unassigned", float("inf")) for _ in range(len(lamps))]
        before = set()

    # Group lamps by (Space, model): Spaces in document order, then unassigned; models in
    # catalogue order — deterministic ids and element order.
    space_order = {s.get("id"): k for k, s in
                   enumerate(tree.getroot().iterfind(".//g:Space", gbxml._NS))}
    model_order = {m: k for k, m in enumerate(models)}
    groups: dict[tuple, list[int]] = {}
    for i, a in enumerate(assigned):
        groups.setdefault((a.space_id or None, str(lamps.at[i, "model_id"])), []).append(i)
    keys = sorted(groups, key=lambda k: (k[0] is None, space_order.get(k[0], 0),
                                         model_order.get(k[1], len(model_order)), k[1]))
    specs = []
    for space_id, model_id in keys:
        model = models.get(model_id)
        lo, hi = _body_box_O(model)
        boxes = [gbxml.box_corners(lo, hi, T_W_O[i]) for i in groups[(space_id, model_id)]]
        specs.append(_spec(model_id, model, space_id, boxes))
    gbxml.add_lighting_systems(tree, specs)

    problems = [p for p in gbxml.check_references(tree) if p not in before]
    if problems:  # our own output must never dangle: a bug, not bad input
        raise RuntimeError("bim: generated gbXML has unresolved references: " + "; ".join(problems))

    out = pd.DataFrame({
        "lamp_id": lamps["lamp_id"].to_numpy().astype("int64"),
        "space_id": [a.space_id for a in assigned],
        "method": [a.method for a in assigned],
        "distance_m": np.asarray([a.distance_m for a in assigned], float),
    }, columns=ASSIGNMENT_COLUMNS)
    return {"gbxml": gbxml.serialize(tree), "assignments": out}

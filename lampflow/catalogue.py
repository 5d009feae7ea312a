"""The lamp catalogue: lamp models with metadata, emitter polygon and 3D mesh (paper §3.1, Table 1).

A catalogue is a YAML file (``catalogue/lamps.yaml`` is the shipped one)::

    models:
      - id: model_1                       # unique, letters/digits/_/-
        mesh: meshes/model_1.obj          # relative to the YAML file; OBJ/GLB/STL/PLY
        mesh_units: m                     # m | cm | mm | in | ft   (default m)
        emitter: {kind: rectangle, size_m: [1.23, 0.16]}
        #        {kind: polygon, corners_m: [[x, y], ...]}  (any order of a convex k-gon)
        #        {kind: circle, diameter_m: 0.2, sides: 32}
        meta: {brand: Osram, series: Lumilux, ...}
      - id: pendant
        l3d: luminaires/pendant/          # an L3D luminaire: directory or its structure.xml
        meta: {...}                       # emitter, mesh and units come from the L3D file

A mesh given with ``mesh:`` must already be in the lamp model frame O (docs/CONTRACTS.md
§3): origin at the centre of the light-emitting surface, +z along the emission
direction (towards the floor for a ceiling lamp), x along the long side. The emitter
then lies in the plane z = 0, centred at the origin.

L3D import (``l3d:``): the geometry files are read with their ``units``, placed by the
``Position``/``Rotation`` of every ``Geometry`` (and ``Joint``) node, and the frame O is
built from the detection-relevant ``LightEmittingObject``: the one whose emission
direction (its local −z, the L3D convention: an unrotated LEO emits downwards) points
most steeply down (ties: the largest area). A direct/indirect pendant therefore keeps
its bottom emitter and ignores the uplight one, which a camera below never sees.
The O axes: z = that emission direction, x = the rectangle's long side (the LEO's local x
for circles), y = z × x. L3D rotations are Euler angles in degrees, order fixed to ZXY
by the L3D spec; we read it as the matrix Rz·Rx·Ry (three.js order 'ZXY', i.e. scipy
intrinsic "ZXY"). The shared examples only rotate about two axes, where the choice
of intrinsic/extrinsic gives the same emitter geometry. ``DefaultRotation`` of joints
is ignored (the neutral pose is used). A ``PendulumConnector`` marks a suspended
luminaire; ``suspension_m`` defaults to the connector's height below the insertion
point. The XML is parsed without entity resolution and without network access.

Errors in the catalogue (missing file, mesh with no faces, unknown units, emitter
not on the mesh, bad fields) raise :class:`lampflow.errors.InputError` naming the
file, the entry (``models[i] (id)``) and the field.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
import yaml
from lxml import etree
from scipy.spatial.transform import Rotation

from .errors import InputError

#: Length units accepted for mesh files (factor to metres).
UNITS_TO_M = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254, "ft": 0.3048}

#: Metadata keys every catalogue entry must provide (``dimensions_m`` is derived when absent).
REQUIRED_META = ("brand", "series", "technology", "lamps_per_luminaire", "power_w", "lumens",
                 "colour_temperature_k", "mounting", "cost_eur")

#: A catalogue emitter corner may be this far (m) from the mesh surface.
EMITTER_TOLERANCE_M = 0.01

MESH_SUFFIXES = (".obj", ".glb", ".gltf", ".stl", ".ply", ".off")


@dataclass
class LampModel:
    """One lamp model of the catalogue (docs/CONTRACTS.md §3), all in frame O, metres.

    Attributes
    ----------
    id : model id (key in :attr:`Catalogue.models`).
    meta : brand, series, technology, lamps_per_luminaire, power_w (per lamp, W),
        luminaire_power_w, lumens (per lamp, lm), colour_temperature_k, dimensions_m
        ([L, W, H] of the luminaire body), mounting ("suspended" | "ceiling" | "recessed"),
        suspension_m (0 for ceiling-fixed), cost_eur, … (free extra keys allowed).
    emitter_corners : (k, 3) float, the light-emitting polygon in frame O, z = 0,
        counter-clockwise seen from +z (from below, i.e. positive signed area in xy).
    emitter_kind : "polygon" or "circle" (a circle is a many-sided polygon).
    emitter_symmetries : index permutations ``p`` such that ``emitter_corners[p]`` is
        the same physical polygon reached by a rotation about z (identity first).
    mesh : the luminaire mesh (``trimesh.Trimesh``), metres, frame O.
    mesh_path : the file the mesh was read from.
    """

    id: str
    meta: dict[str, Any]
    emitter_corners: np.ndarray
    emitter_kind: str
    emitter_symmetries: list[list[int]]
    mesh: trimesh.Trimesh
    mesh_path: Path

    @property
    def bbox_corners_O(self) -> np.ndarray:
        """(8, 3) corners of the mesh's axis-aligned bounding box in frame O (m)."""
        (x0, y0, z0), (x1, y1, z1) = self.mesh.bounds
        return np.array([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)], float)


@dataclass
class Catalogue:
    """The lamp catalogue: ``models`` ordered as in the YAML file; ``path`` is the YAML file."""

    models: dict[str, LampModel]
    path: Path
    files: list[Path] = field(default_factory=list)

    def __getitem__(self, model_id: str) -> LampModel:
        return self.models[model_id]

    def __iter__(self):
        return iter(self.models.values())

    def __len__(self) -> int:
        return len(self.models)

    @property
    def ids(self) -> list[str]:
        return list(self.models)


# --------------------------------------------------------------------------- emitters

def polygon_symmetries(corners_xy: np.ndarray, tol: float = 1e-6) -> list[list[int]]:
    """Cyclic corner shifts that map a polygon onto itself by a rotation about its centre (z).

    ``corners_xy`` is (k, 2), centred at the origin. Returns permutations ``p`` with
    ``R(θ_s) · corners[i] = corners[p[i]]`` for some angle θ_s; identity first.
    """
    c = np.asarray(corners_xy, float)
    k = len(c)
    scale = max(float(np.abs(c).max()), 1e-9)
    out = []
    for s in range(k):
        p = [(i + s) % k for i in range(k)]
        th = math.atan2(c[s, 1], c[s, 0]) - math.atan2(c[0, 1], c[0, 0])
        R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
        if np.allclose(c @ R.T, c[p], atol=tol * scale):
            out.append(p)
    return out


def make_emitter(kind: str, *, size=None, corners=None, diameter=None, sides: int = 32):
    """Emitter polygon in frame O: (corners (k,3), emitter_kind, symmetries).

    Rectangle ``size = (L, W)`` (L ≥ W put along x), convex ``corners`` (any order; sorted
    counter-clockwise seen from +z, centred by construction of the caller), or circle
    of ``diameter`` as a regular ``sides``-gon. A circle has a continuous symmetry that a
    corner ordering cannot express: only the identity is listed (CONTRACTS.md §3).
    """
    if kind == "rectangle":
        L, W = sorted((float(size[0]), float(size[1])), reverse=True)
        xy = np.array([[-L / 2, -W / 2], [L / 2, -W / 2], [L / 2, W / 2], [-L / 2, W / 2]])
        out_kind = "polygon"
    elif kind == "polygon":
        xy = np.asarray(corners, float)
        ang = np.arctan2(xy[:, 1] - xy[:, 1].mean(), xy[:, 0] - xy[:, 0].mean())
        xy = xy[np.argsort(ang)]           # counter-clockwise seen from +z
        out_kind = "polygon"
    elif kind == "circle":
        r = float(diameter) / 2
        th = 2 * np.pi * np.arange(sides) / sides
        xy = np.c_[r * np.cos(th), r * np.sin(th)]
        out_kind = "circle"
    else:
        raise ValueError(kind)
    sym = [list(range(len(xy)))] if out_kind == "circle" else polygon_symmetries(xy)
    return np.c_[xy, np.zeros(len(xy))], out_kind, sym


def _signed_area(xy: np.ndarray) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


# --------------------------------------------------------------------------- meshes

def load_mesh_file(path: Path, units: str, *, where: Path, fld: str, entry: str,
                   line: int | None = None) -> trimesh.Trimesh:
    """Read a mesh file as one triangle mesh in metres, coincident vertices merged.

    Vertex merging by position makes face adjacency (needed by the sharp-edge test)
    independent of how the exporter split vertices by normals/UVs.
    """
    if units not in UNITS_TO_M:
        raise InputError(where, fld, f"{entry}: unknown length units {units!r}; "
                         f"expected one of {sorted(UNITS_TO_M)}", line)
    if not path.is_file():
        raise InputError(where, fld, f"{entry}: mesh file {path} does not exist", line)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(where, fld, f"{entry}: {path.name}: unsupported mesh format; "
                         f"expected one of {', '.join(MESH_SUFFIXES)}", line)
    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many kinds; the user needs the file named
        raise InputError(where, fld, f"{entry}: cannot read mesh {path}: {exc}", line) from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(where, fld, f"{entry}: mesh {path} has no faces", line)
    mesh = trimesh.Trimesh(np.asarray(mesh.vertices, float) * UNITS_TO_M[units],
                           np.asarray(mesh.faces), process=False)
    mesh.merge_vertices()
    mesh.update_faces(mesh.nondegenerate_faces())
    if len(mesh.faces) == 0:
        raise InputError(where, fld, f"{entry}: mesh {path} has only degenerate faces", line)
    return mesh


def check_emitter_on_mesh(mesh: trimesh.Trimesh, corners: np.ndarray, *, where: Path, fld: str,
                          entry: str, tol: float = EMITTER_TOLERANCE_M,
                          line: int | None = None) -> None:
    """Every emitter corner must lie within ``tol`` (m) of the mesh surface."""
    _, dist, _ = trimesh.proximity.closest_point(mesh, corners)
    worst = float(np.max(dist))
    if worst > tol:
        raise InputError(where, fld, f"{entry}: the emitter is not on the mesh: a corner is "
                         f"{worst * 1000:.1f} mm from the surface (tolerance "
                         f"{tol * 1000:.0f} mm); the mesh must be in the lamp frame O "
                         f"(emitter centred at the origin in the plane z = 0)", line)


# --------------------------------------------------------------------------- L3D

def _vec(node, tag: str, where: Path, entry: str) -> np.ndarray:
    el = node.find(tag)
    if el is None:
        return np.zeros(3)
    try:
        return np.array([float(el.get(a)) for a in ("x", "y", "z")])
    except (TypeError, ValueError):
        raise InputError(where, f"{node.tag}[{node.get('partName')}]/{tag}",
                         f"{entry}: expected numeric x, y, z attributes") from None


def _node_pose(node, where: Path, entry: str) -> np.ndarray:
    """4×4 pose (parent ← node) of an L3D node from its Position (m) and Rotation (deg, ZXY)."""
    T = np.eye(4)
    rx, ry, rz = _vec(node, "Rotation", where, entry)
    T[:3, :3] = Rotation.from_euler("ZXY", [rz, rx, ry], degrees=True).as_matrix()
    T[:3, 3] = _vec(node, "Position", where, entry)
    return T


def parse_xml_safely(path: Path, entry: str) -> etree._ElementTree:
    """Parse untrusted XML: no entity resolution, no network, no huge trees."""
    parser = etree.XMLParser(resolve_entities=False, no_network=True, huge_tree=False,
                             remove_comments=True)
    try:
        return etree.parse(str(path), parser)
    except (OSError, etree.XMLSyntaxError) as exc:
        raise InputError(path, None, f"{entry}: not a well-formed XML file ({exc})") from None


def load_l3d(path: Path, *, entry: str = "l3d") -> tuple[trimesh.Trimesh, np.ndarray, str, list, dict, list[Path]]:
    """Import an L3D luminaire (directory or its ``structure.xml``) into the lamp frame O.

    Returns ``(mesh_O, emitter_corners (k,3), emitter_kind, symmetries, derived_meta, files)``
    where ``files`` are structure.xml and every geometry file. See the module docstring
    for the frame and emitter choice.
    """
    path = Path(path)
    xml_path = path / "structure.xml" if path.is_dir() else path
    if not xml_path.is_file():
        raise InputError(xml_path, None, f"{entry}: L3D structure.xml does not exist")
    root = parse_xml_safely(xml_path, entry).getroot()
    base = xml_path.parent
    geo_defs = {}
    for g in root.iter("GeometryFileDefinition"):
        gid, fname, units = g.get("id"), g.get("filename"), g.get("units")
        fld = f"GeometryFileDefinition[{gid}]"
        if not gid or not fname:
            raise InputError(xml_path, fld, f"{entry}: needs id and filename attributes")
        if units not in UNITS_TO_M:
            raise InputError(xml_path, f"{fld}/@units", f"{entry}: unknown length units "
                             f"{units!r}; expected one of {sorted(UNITS_TO_M)}")
        # L3D containers keep each model in a directory named after its id; the shared
        # examples keep it next to structure.xml: accept both.
        cand = [base / gid / fname, base / fname]
        fpath = next((c for c in cand if c.is_file()), cand[-1])
        geo_defs[gid] = (fpath, units, fld)

    meshes, leos, pendulums, files = [], [], [], [xml_path]

    def walk(node, T_parent):
        T = T_parent @ _node_pose(node, xml_path, entry)
        if node.tag == "Geometry":
            ref = node.find("GeometryReference")
            gid = ref.get("geometryId") if ref is not None else None
            if gid not in geo_defs:
                raise InputError(xml_path, f"Geometry[{node.get('partName')}]/GeometryReference",
                                 f"{entry}: unknown geometryId {gid!r}")
            fpath, units, fld = geo_defs[gid]
            m = load_mesh_file(fpath, units, where=xml_path, fld=fld, entry=entry)
            m.apply_transform(T)
            meshes.append(m)
            if fpath not in files:
                files.append(fpath)
            for leo in node.findall("LightEmittingObjects/LightEmittingObject"):
                leos.append((leo, T @ _node_pose(leo, xml_path, entry)))
            for pc in node.findall("PendulumConnectors/PendulumConnector"):
                pendulums.append((T @ np.r_[[float(pc.get(a)) for a in "xyz"], 1.0])[:3])
            for j in node.findall("Joints/Joint"):
                walk(j, T)
        elif node.tag == "Joint":
            for g in node.findall("Geometries/Geometry"):
                walk(g, T)

    structure = root.find("Structure")
    if structure is None or not structure.findall("Geometry"):
        raise InputError(xml_path, "Structure", f"{entry}: no Geometry element")
    for g in structure.findall("Geometry"):
        walk(g, np.eye(4))
    if not leos:
        raise InputError(xml_path, "LightEmittingObject", f"{entry}: no light-emitting object")

    def describe(leo, T):
        rect, circ = leo.find("Rectangle"), leo.find("Circle")
        try:
            if rect is not None:
                sx, sy = float(rect.get("sizeX")), float(rect.get("sizeY"))
                area, shape = sx * sy, ("rectangle", (sx, sy))
            elif circ is not None:
                d = float(circ.get("diameter"))
                area, shape = math.pi * d * d / 4, ("circle", d)
            else:
                raise InputError(xml_path, f"LightEmittingObject[{leo.get('partName')}]",
                                 f"{entry}: expected a Rectangle or a Circle")
        except (TypeError, ValueError):
            raise InputError(xml_path, f"LightEmittingObject[{leo.get('partName')}]",
                             f"{entry}: non-numeric size") from None
        emit_dir = T[:3, :3] @ np.array([0.0, 0.0, -1.0])
        return emit_dir, area, shape

    described = [(leo, T, *describe(leo, T)) for leo, T in leos]
    # most downward emission first, then largest area (round to ignore float noise)
    described.sort(key=lambda d: (round(float(d[2][2]), 6), -d[3]))
    leo, T_L_leo, emit_dir, _, (kind, dims) = described[0]
    z_O = emit_dir / np.linalg.norm(emit_dir)
    if kind == "rectangle":
        sx, sy = dims
        long_local = np.array([1.0, 0, 0]) if sx >= sy else np.array([0, 1.0, 0])
        corners, ekind, sym = make_emitter("rectangle", size=dims)
    else:
        long_local = np.array([1.0, 0, 0])
        corners, ekind, sym = make_emitter("circle", diameter=dims, sides=32)
    x_O = T_L_leo[:3, :3] @ long_local
    x_O = x_O - z_O * (x_O @ z_O)
    x_O /= np.linalg.norm(x_O)
    T_L_O = np.eye(4)
    T_L_O[:3, :3] = np.c_[x_O, np.cross(z_O, x_O), z_O]
    T_L_O[:3, 3] = T_L_leo[:3, 3]
    T_O_L = np.linalg.inv(T_L_O)
    mesh = trimesh.util.concatenate(meshes)
    mesh.apply_transform(T_O_L)
    mesh.merge_vertices()
    derived = {"l3d_emitter": leo.get("partName"),
               "dimensions_m": [round(float(v), 6) for v in mesh.extents]}
    if pendulums:
        # suspension length: connector height below the insertion point (L3D origin)
        p_O = (T_O_L @ np.r_[np.asarray(pendulums[0]), 1.0])[:3]
        ins_O = T_O_L[:3, 3]
        derived["mounting"] = "suspended"
        derived["suspension_m"] = round(float(abs((ins_O - p_O) @ np.array([0, 0, 1.0]))), 6)
    return mesh, corners, ekind, sym, derived, files


# --------------------------------------------------------------------------- YAML

class _LineLoader(yaml.SafeLoader):
    """SafeLoader that remembers the line of every mapping (key ``__line__``)."""


def _construct_mapping(loader, node, deep=False):
    mapping = yaml.SafeLoader.construct_mapping(loader, node, deep=deep)
    mapping["__line__"] = node.start_mark.line + 1
    return mapping


_LineLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def _strip_lines(obj):
    if isinstance(obj, dict):
        return {k: _strip_lines(v) for k, v in obj.items() if k != "__line__"}
    if isinstance(obj, list):
        return [_strip_lines(v) for v in obj]
    return obj


def _num_list(val, n, where, fld, entry, line):
    try:
        out = [float(v) for v in val]
    except (TypeError, ValueError):
        out = []
    if len(out) != n or not all(v > 0 and math.isfinite(v) for v in out):
        raise InputError(where, fld, f"{entry}: expected {n} positive numbers (m)", line)
    return out


def _parse_emitter(spec, where, fld, entry, line):
    if not isinstance(spec, dict) or "kind" not in spec:
        raise InputError(where, fld, f"{entry}: expected a mapping with 'kind' "
                         "(rectangle | polygon | circle)", line)
    kind = spec["kind"]
    if kind == "rectangle":
        return make_emitter("rectangle", size=_num_list(spec.get("size_m"), 2, where,
                                                         fld + ".size_m", entry, line))
    if kind == "circle":
        (d,) = _num_list([spec.get("diameter_m")], 1, where, fld + ".diameter_m", entry, line)
        sides = spec.get("sides", 32)
        if not isinstance(sides, int) or sides < 8:
            raise InputError(where, fld + ".sides", f"{entry}: expected an integer ≥ 8", line)
        return make_emitter("circle", diameter=d, sides=sides)
    if kind == "polygon":
        pts = spec.get("corners_m")
        try:
            xy = np.asarray(pts, float)
        except (TypeError, ValueError):
            xy = np.zeros((0,))
        if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 3:
            raise InputError(where, fld + ".corners_m", f"{entry}: expected ≥ 3 [x, y] corners (m)", line)
        if np.linalg.norm(xy.mean(0)) > 1e-3 * np.abs(xy).max():
            raise InputError(where, fld + ".corners_m", f"{entry}: the emitter polygon must be "
                             "centred at the origin of frame O", line)
        corners, ekind, sym = make_emitter("polygon", corners=xy)
        if abs(_signed_area(corners[:, :2])) < 1e-8:
            raise InputError(where, fld + ".corners_m", f"{entry}: degenerate polygon", line)
        return corners, ekind, sym
    raise InputError(where, fld + ".kind", f"{entry}: unknown emitter kind {kind!r}; expected "
                     "rectangle, polygon or circle", line)


def load_catalogue(path: str | Path) -> tuple[Catalogue, list[Path]]:
    """Read a catalogue YAML: the pipeline.yaml ``sources.catalogue.loader``.

    Returns ``(catalogue, files)`` where ``files`` = the YAML file and every mesh /
    L3D file it uses (their bytes enter the cache key of the stages that read the
    catalogue). Raises :class:`InputError` on any defect, naming the entry.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, None, "catalogue file does not exist")
    try:
        doc = yaml.load(path.read_text(), Loader=_LineLoader)
    except yaml.YAMLError as exc:
        line = getattr(getattr(exc, "problem_mark", None), "line", None)
        raise InputError(path, None, f"not valid YAML ({exc})",
                         None if line is None else line + 1) from None
    if not isinstance(doc, dict) or not isinstance(doc.get("models"), list) or not doc["models"]:
        raise InputError(path, "models", "expected a non-empty list of lamp models")
    base = path.parent
    models: dict[str, LampModel] = {}
    files: list[Path] = [path]
    for i, raw in enumerate(doc["models"]):
        if not isinstance(raw, dict):
            raise InputError(path, f"models[{i}]", "expected a mapping")
        line = raw.get("__line__")
        mid = raw.get("id")
        entry = f"models[{i}] ({mid})"
        fld = f"models[{i}]"
        if not isinstance(mid, str) or not re.fullmatch(r"[A-Za-z][A-Za-z0-9_\-]*", mid):
            raise InputError(path, fld + ".id", f"{entry}: expected an id of letters, digits, _ "
                             "or - starting with a letter", line)
        if mid in models:
            raise InputError(path, fld + ".id", f"{entry}: duplicate model id", line)
        meta = _strip_lines(raw.get("meta") or {})
        if not isinstance(meta, dict):
            raise InputError(path, fld + ".meta", f"{entry}: expected a mapping", line)
        if ("mesh" in raw) == ("l3d" in raw):
            raise InputError(path, fld, f"{entry}: give exactly one of 'mesh' or 'l3d'", line)
        if "l3d" in raw:
            if "emitter" in raw:
                raise InputError(path, fld + ".emitter", f"{entry}: the emitter of an L3D entry "
                                 "comes from its LightEmittingObject; remove 'emitter'", line)
            l3d_path = base / str(raw["l3d"])
            if not l3d_path.exists():
                raise InputError(path, fld + ".l3d", f"{entry}: L3D path {l3d_path} does not exist", line)
            mesh, corners, ekind, sym, derived, used = load_l3d(l3d_path, entry=entry)
            mesh_path = used[1] if len(used) > 1 else used[0]
            for k, v in derived.items():
                meta.setdefault(k, v)
            files += [f for f in used if f not in files]
        else:
            units = raw.get("mesh_units", "m")
            mesh_path = base / str(raw["mesh"])
            mesh = load_mesh_file(mesh_path, units if isinstance(units, str) else repr(units),
                                  where=path, fld=fld + ".mesh", entry=entry, line=line)
            if "emitter" not in raw:
                raise InputError(path, fld + ".emitter", f"{entry}: missing emitter", line)
            corners, ekind, sym = _parse_emitter(raw["emitter"], path, fld + ".emitter", entry, line)
            meta.setdefault("dimensions_m", [round(float(v), 6) for v in mesh.extents])
            if mesh_path not in files:
                files.append(mesh_path)
        check_emitter_on_mesh(mesh, corners, where=path, fld=fld + ".emitter", entry=entry, line=line)
        missing = [k for k in REQUIRED_META if k not in meta]
        if missing:
            raise InputError(path, fld + ".meta", f"{entry}: missing metadata {missing}", line)
        meta.setdefault("suspension_m", 0.0)
        models[mid] = LampModel(id=mid, meta=meta, emitter_corners=corners, emitter_kind=ekind,
                                emitter_symmetries=sym, mesh=mesh, mesh_path=mesh_path)
    return Catalogue(models=models, path=path, files=list(files)), files

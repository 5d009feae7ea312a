"""survey.yaml: loading and validation (DESIGN §3).

Fields (paths relative to the survey file):

```yaml
name: lab                                   # str, default: the survey folder's name
frames: {video: frames.mp4, stride: 1, t0: 0.0, fps: 30}   # or {images: "frames/*.png", timestamps: times.csv}
camera: {intrinsics: camera.yaml, extrinsic: [tx, ty, tz, qx, qy, qz, qw]}  # T_D_C, sensor ← camera
poses: poses.tum                            # or {file: poses.tum, max_gap_s: 1.5, on_gap: error|skip}
catalogue: ../../catalogue/lamps.yaml       # default: the shipped catalogue
building: building.xml                      # optional gbXML
ground_truth: ground_truth/                 # optional: enables accuracy reports
params: {candidates: {roll_max_deg: 20}}    # overrides of pipeline.yaml defaults
cache: cache/                               # default: <project>/cache
reports: reports/                           # default: <project>/reports/<name>
scheduler: {kind: processes, workers: 2}    # sync | threads | processes | local | {address: tcp://host:8786}
batch_size: 32                              # frames per per-frame task
drop_after_use: [tensors]                   # delete each output of these stages once every stage reading it committed
```

Source fields (catalogue, building, ground_truth, …) are those declared under
``sources:`` in pipeline.yaml. Every error is an :class:`InputError` naming the
survey file, the field (dotted) and what was expected.
"""
from __future__ import annotations

import difflib
import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .errors import InputError
from .pipeline import Pipeline

ENGINE_FIELDS = ("name", "frames", "camera", "poses", "params", "cache", "reports", "scheduler", "batch_size",
                 "drop_after_use")
SCHEDULER_KINDS = ("sync", "threads", "processes", "local")
DEFAULT_MAX_GAP_S = 1.5   # 3 periods of the ≈2 Hz rig


@dataclass
class Survey:
    path: Path
    name: str
    frames: dict[str, Any]
    intrinsics: Path
    extrinsic_tq: list[float]      # T_D_C as [tx, ty, tz, qx, qy, qz, qw], unit quaternion
    poses: Path
    max_gap_s: float
    on_gap: str
    sources: dict[str, Path | None]
    params: dict[str, dict[str, Any]]
    cache: Path | None
    reports: Path | None
    scheduler: dict[str, Any] = field(default_factory=dict)
    batch_size: int = 32
    drop_after_use: list[str] = field(default_factory=list)

    @property
    def base(self) -> Path:
        return self.path.parent

    @functools.cached_property
    def T_D_C(self) -> np.ndarray:
        """4×4 pose sensor ← camera, built when first used (scipy's Rotation: a warm run takes it
        from the engine's memo and imports no scipy, issue 10)."""
        from .transforms import pose_from_tq
        return pose_from_tq(self.extrinsic_tq)


def _suggest(word: str, options) -> str:
    close = difflib.get_close_matches(word, list(options), n=1)
    return f"; did you mean '{close[0]}'?" if close else ""


def _type_name(v) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
            list: "a list", dict: "a mapping"}.get(type(v), type(v).__name__)


def check_param_type(file, fieldname: str, value, default):
    """Coerce/validate a parameter override against the type of its declared default."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise InputError(file, fieldname, f"expected a boolean (default {default}), got {value!r}")
        return value
    if isinstance(default, (int, float)) and not isinstance(default, bool):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(file, fieldname, f"expected a number (default {default}), got {value!r}"
                             + (" — write floats like 1.0e-3, PyYAML reads 1e-3 as a string"
                                if isinstance(value, str) and "e" in value.lower() else ""))
        if isinstance(default, int) and isinstance(value, float) and not value.is_integer():
            raise InputError(file, fieldname, f"expected an integer (default {default}), got {value!r}")
        return type(default)(value)
    if default is not None and not isinstance(value, type(default)):
        raise InputError(file, fieldname, f"expected {_type_name(default)} (default {default!r}), got {value!r}")
    return value


def load_survey(path: str | Path, pipeline: Pipeline) -> Survey:
    """Read and validate a survey file against the pipeline's declared sources and parameters."""
    path = Path(path).resolve()
    if not path.is_file():
        raise InputError(path, None, "survey file does not exist")
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        problem = getattr(exc, "problem", None) or str(exc)
        raise InputError(path, None, f"not valid YAML: {problem}",
                         line=mark.line + 1 if mark is not None else None) from None
    except UnicodeDecodeError:
        raise InputError(path, None, "not a UTF-8 text file") from None
    if not isinstance(doc, dict):
        raise InputError(path, None, "expected a mapping of survey fields at the top level")
    base = path.parent
    source_fields = {s.field: s for s in pipeline.sources.values()}
    known = set(ENGINE_FIELDS) | set(source_fields)
    for key in doc:
        if key not in known:
            raise InputError(path, str(key), f"unknown field{_suggest(str(key), known)}")

    def req(name):
        if name not in doc or doc[name] is None:
            raise InputError(path, name, "required field is missing")
        return doc[name]

    def existing(fieldname, rel, kind="file"):
        if not isinstance(rel, str) or not rel:
            raise InputError(path, fieldname, f"expected a path (string), got {rel!r}")
        p = (base / rel).resolve()
        if kind == "file" and not p.is_file() or kind == "any" and not p.exists():
            raise InputError(path, fieldname, f"{p} does not exist")
        return p

    name = doc.get("name", base.name)
    if not isinstance(name, str) or not name:
        raise InputError(path, "name", f"expected a non-empty string, got {name!r}")

    frames = req("frames")
    if not isinstance(frames, dict):
        raise InputError(path, "frames", "expected a mapping with 'video' or 'images'")
    allowed = {"video", "images", "timestamps", "fps", "stride", "t0"}
    for k in frames:
        if k not in allowed:
            raise InputError(path, f"frames.{k}", f"unknown field{_suggest(k, allowed)}")
    if ("video" in frames) == ("images" in frames):
        raise InputError(path, "frames", "expected exactly one of 'video' or 'images'")
    for k in ("video", "images", "timestamps"):
        if k in frames and not isinstance(frames[k], str):
            raise InputError(path, f"frames.{k}", f"expected a path (string), got {frames[k]!r}")
    stride = frames.get("stride", 1)
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise InputError(path, "frames.stride", f"expected an integer ≥ 1, got {stride!r}")
    for k in ("fps", "t0"):
        v = frames.get(k)
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise InputError(path, f"frames.{k}", f"expected a number, got {v!r}")
    if frames.get("fps") is not None and frames["fps"] <= 0:
        raise InputError(path, "frames.fps", "expected a positive number")

    cam = req("camera")
    if not isinstance(cam, dict):
        raise InputError(path, "camera", "expected a mapping {intrinsics: FILE, extrinsic: [tx,ty,tz,qx,qy,qz,qw]}")
    for k in cam:
        if k not in ("intrinsics", "extrinsic"):
            raise InputError(path, f"camera.{k}", f"unknown field{_suggest(k, ('intrinsics', 'extrinsic'))}")
    intrinsics = existing("camera.intrinsics", cam.get("intrinsics"))
    ext = cam.get("extrinsic", [0, 0, 0, 0, 0, 0, 1])
    if (not isinstance(ext, list) or len(ext) != 7
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in ext)):
        raise InputError(path, "camera.extrinsic", f"expected 7 numbers [tx, ty, tz, qx, qy, qz, qw], got {ext!r}")
    qn = float(np.linalg.norm(ext[3:]))
    if not 0.9 < qn < 1.1:
        raise InputError(path, "camera.extrinsic", f"quaternion norm {qn:.3f} is not ≈ 1")
    ext = [float(v) for v in ext[:3]] + [float(v) for v in np.asarray(ext[3:], float) / qn]

    poses = req("poses")
    if isinstance(poses, str):
        poses = {"file": poses}
    if not isinstance(poses, dict):
        raise InputError(path, "poses", "expected a path or {file, max_gap_s, on_gap}")
    for k in poses:
        if k not in ("file", "max_gap_s", "on_gap"):
            raise InputError(path, f"poses.{k}", f"unknown field{_suggest(k, ('file', 'max_gap_s', 'on_gap'))}")
    pose_file = existing("poses.file" if "file" in poses else "poses", poses.get("file"))
    max_gap = poses.get("max_gap_s", DEFAULT_MAX_GAP_S)
    if isinstance(max_gap, bool) or not isinstance(max_gap, (int, float)) or max_gap <= 0:
        raise InputError(path, "poses.max_gap_s", f"expected a positive number of seconds, got {max_gap!r}")
    on_gap = poses.get("on_gap", "error")
    if on_gap not in ("error", "skip"):
        raise InputError(path, "poses.on_gap", f"expected 'error' or 'skip', got {on_gap!r}")

    sources: dict[str, Path | None] = {}
    for sname, spec in pipeline.sources.items():
        rel = doc.get(spec.field)
        if rel is None and spec.default is not None:
            sources[sname] = (pipeline.root / spec.default).resolve()
            continue
        if rel is None:
            if spec.required:
                raise InputError(path, spec.field, "required field is missing")
            sources[sname] = None
            continue
        sources[sname] = existing(spec.field, rel, kind="any")

    params = doc.get("params") or {}
    if not isinstance(params, dict):
        raise InputError(path, "params", "expected a mapping {stage: {parameter: value}}")
    checked: dict[str, dict[str, Any]] = {}
    for sname, over in params.items():
        if sname not in pipeline.stages:
            raise InputError(path, f"params.{sname}", f"unknown stage{_suggest(str(sname), pipeline.stages)}")
        if not isinstance(over, dict):
            raise InputError(path, f"params.{sname}", "expected a mapping {parameter: value}")
        declared = pipeline.stages[sname].params
        checked[sname] = {}
        for pname, value in over.items():
            fname = f"params.{sname}.{pname}"
            if pname not in declared:
                raise InputError(path, fname, f"unknown parameter of stage '{sname}'"
                                 f"{_suggest(str(pname), declared)}")
            checked[sname][pname] = check_param_type(path, fname, value, declared[pname])

    def opt_dir(fieldname):
        v = doc.get(fieldname)
        if v is None:
            return None
        if not isinstance(v, str):
            raise InputError(path, fieldname, f"expected a directory path (string), got {v!r}")
        return (base / v).resolve()

    sched = doc.get("scheduler") or {}
    if isinstance(sched, str):
        sched = {"kind": sched}
    if not isinstance(sched, dict):
        raise InputError(path, "scheduler", "expected sync | threads | processes | local or {kind, workers} or {address}")
    for k in sched:
        if k not in ("kind", "workers", "address"):
            raise InputError(path, f"scheduler.{k}", f"unknown field{_suggest(k, ('kind', 'workers', 'address'))}")
    if "kind" in sched and sched["kind"] not in SCHEDULER_KINDS:
        raise InputError(path, "scheduler.kind", f"expected one of {SCHEDULER_KINDS}, got {sched['kind']!r}")
    if "workers" in sched and (isinstance(sched["workers"], bool) or not isinstance(sched["workers"], int)
                               or sched["workers"] < 1):
        raise InputError(path, "scheduler.workers", f"expected an integer ≥ 1, got {sched['workers']!r}")
    batch = doc.get("batch_size", 32)
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise InputError(path, "batch_size", f"expected an integer ≥ 1, got {batch!r}")

    drop = doc.get("drop_after_use") or []
    if not isinstance(drop, list) or not all(isinstance(d, str) for d in drop):
        raise InputError(path, "drop_after_use", f"expected a list of stage names, got {drop!r}")
    for d in drop:
        if d not in pipeline.stages:
            raise InputError(path, "drop_after_use", f"unknown stage '{d}'{_suggest(d, pipeline.stages)}")
        if pipeline.stages[d].publish:
            raise InputError(path, "drop_after_use", f"stage '{d}' publishes reports; it cannot be dropped")

    return Survey(path=path, name=name, frames=frames, intrinsics=intrinsics, extrinsic_tq=ext, poses=pose_file,
                  max_gap_s=float(max_gap), on_gap=on_gap, sources=sources, params=checked,
                  cache=opt_dir("cache"), reports=opt_dir("reports"), scheduler=sched, batch_size=batch, drop_after_use=drop)

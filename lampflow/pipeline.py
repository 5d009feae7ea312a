"""pipeline.yaml: the declared DAG of stages (docs/CONTRACTS.md; DESIGN §1, §5).

The engine builds everything from this file alone. Loading checks, and reports
as :class:`~lampflow.errors.PipelineError` naming the stage and field: unknown
keys, a granularity or format that does not exist, an input naming an unknown
source or stage output, a cycle, a function whose module cannot be found or does not
define it (checked from the source; modules are imported when their stage runs), a code
file that does not exist.
"""
from __future__ import annotations

import ast
import difflib
import functools
import graphlib
import hashlib
import importlib
import importlib.util
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import yaml

from .errors import PipelineError

#: sources the engine provides itself (it schedules over frames, so it knows them)
BUILTIN_SOURCES = ("frame", "camera", "extrinsic", "frame_poses", "frame_index", "frame_samples", "run_records")
PER_FRAME_SOURCES = ("frame",)
FORMATS = ("parquet", "zarr", "xml", "files", "json")
GRANULARITIES = ("global", "per_frame")
STAGE_KEYS = {"function", "granularity", "inputs", "outputs", "params", "code", "publish", "volatile", "doc"}


@dataclass(frozen=True)
class InputRef:
    """Where a stage input comes from: ``source.NAME`` or ``STAGE.OUTPUT``."""

    kind: str    # "source" | "stage"
    name: str    # source name or stage name
    output: str | None = None

    def __str__(self) -> str:
        return f"source.{self.name}" if self.kind == "source" else f"{self.name}.{self.output}"


@dataclass
class SourceSpec:
    name: str
    field: str
    loader: str
    required: bool
    default: str | None


@dataclass
class StageSpec:
    name: str
    function: str
    granularity: str
    inputs: dict[str, InputRef]
    outputs: dict[str, str]
    params: dict[str, Any]
    code: list[Path]
    publish: list[str] = field(default_factory=list)   # outputs copied to the survey's reports dir
    # volatile: not cached, recomputed whenever reports are published (timing/memory pages
    # read the cache's metadata records, which differ on every run)
    volatile: bool = False

    @property
    def per_frame(self) -> bool:
        return self.granularity == "per_frame"

    def load_function(self) -> Callable:
        return import_object(self.function, f"stage '{self.name}': function")


@dataclass
class Pipeline:
    path: Path
    root: Path
    sources: dict[str, SourceSpec]
    stages: dict[str, StageSpec]   # in topological order

    def upstream(self, name: str) -> list[str]:
        """Stages ``name`` reads directly."""
        return sorted({r.name for r in self.stages[name].inputs.values() if r.kind == "stage"})

    def ancestors(self, name: str) -> set[str]:
        seen, todo = set(), [name]
        while todo:
            for up in self.upstream(todo.pop()):
                if up not in seen:
                    seen.add(up)
                    todo.append(up)
        return seen

    def descendants(self, name: str) -> set[str]:
        return {s for s in self.stages if name in self.ancestors(s)}

    def code_digest(self, name: str) -> str:
        """SHA-256 of the stage's code files (its function's module always included)."""
        st = self.stages[name]
        files = list(st.code)
        src = _module_file(st.function, f"stage '{name}': function")
        if src and Path(src).resolve() not in files:
            files.append(Path(src).resolve())
        h = hashlib.sha256()
        for f in sorted(files, key=lambda p: str(p)):
            rel = f.relative_to(self.root) if f.is_relative_to(self.root) else f.name
            h.update(str(rel).encode())
            h.update(f.read_bytes())
        return h.hexdigest()


def _split_spec(spec: str, what: str) -> tuple[str, str]:
    if not isinstance(spec, str) or ":" not in spec:
        raise PipelineError(f"{what} {spec!r} must be 'module:function'")
    mod_name, attr = spec.split(":", 1)
    return mod_name, attr


def _module_file(spec: str, what: str) -> str | None:
    """The source file of ``module:attr``'s module, found without running the module."""
    mod_name, _ = _split_spec(spec, what)
    try:
        found = importlib.util.find_spec(mod_name)
    except Exception as exc:  # noqa: BLE001 - a parent package that fails to import
        raise PipelineError(f"{what} {spec!r}: cannot import module {mod_name!r} ({type(exc).__name__}: {exc})") from exc
    if found is None:
        raise PipelineError(f"{what} {spec!r}: cannot import module {mod_name!r} (ModuleNotFoundError: "
                            f"No module named {mod_name!r})")
    return found.origin if found.has_location else None


def check_object(spec: str, what: str) -> None:
    """Check that ``module:attr`` names a function, reading the module's source, not running it.

    Loading the pipeline used to import every stage and loader module (trimesh, scipy, numba,
    matplotlib, ...): 3.4 s of a 7.3 s warm rerun that then ran none of them (issue 10). A module
    is imported when its stage or loader runs (:func:`import_object`); a module whose source is
    not a ``.py`` file (compiled) is imported here to be checked.
    """
    src = _module_file(spec, what)
    mod_name, attr = _split_spec(spec, what)
    if not (src and src.endswith(".py")):
        import_object(spec, what)
        return
    try:
        text = Path(src).read_bytes()
    except OSError as exc:
        raise PipelineError(f"{what} {spec!r}: cannot import module {mod_name!r} ({type(exc).__name__}: {exc})") from exc
    # A top-level `def attr(` / `class attr` / `attr =` line settles it without parsing: ast.parse of the
    # stage modules (~10k lines, compiled from source again on every run where bytecode is not written)
    # was 0.25-0.5 s of a warm `lampflow run` (issue 10). Anything else (imports, tuple targets) is parsed.
    if _top_level_binding(attr).search(text):
        return
    names = _module_names(src, text)
    if attr not in names:
        raise PipelineError(f"{what} {spec!r}: module {mod_name!r} has no function {attr!r}")


@functools.lru_cache(maxsize=256)
def _top_level_binding(attr: str) -> "re.Pattern[bytes]":
    a = re.escape(attr.encode())
    return re.compile(rb"^(?:(?:async[ \t]+)?def|class)[ \t]+" + a + rb"\b|^" + a + rb"[ \t]*(?::[^=\n]*)?=(?!=)", re.M)


def _module_names(src: str, text: bytes) -> set[str]:
    """Names bound by a module's top-level statements (read from its source, not run)."""
    mod_name = Path(src).stem
    try:
        tree = ast.parse(text, filename=src)
    except SyntaxError as exc:
        raise PipelineError(f"module {mod_name!r} ({src}) does not parse ({type(exc).__name__}: {exc})") from exc
    names = set()
    for node in tree.body:      # top-level definitions, assignments and imports bind module attributes
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            for t in (node.targets if isinstance(node, ast.Assign) else [node.target]):
                names.update(n.id for n in ast.walk(t) if isinstance(n, ast.Name))
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names.update((a.asname or a.name).split(".")[0] for a in node.names)
    return names


def import_object(spec: str, what: str):
    """Import ``module:attr``; raise :class:`PipelineError` saying what failed."""
    mod_name, attr = _split_spec(spec, what)
    try:
        mod = importlib.import_module(mod_name)
    except Exception as exc:  # noqa: BLE001 - report any import failure as a pipeline defect
        raise PipelineError(f"{what} {spec!r}: cannot import module {mod_name!r} ({type(exc).__name__}: {exc})") from exc
    obj = getattr(mod, attr, None)
    if obj is None or not callable(obj):
        raise PipelineError(f"{what} {spec!r}: module {mod_name!r} has no function {attr!r}")
    return obj


def _suggest(word: str, options) -> str:
    close = difflib.get_close_matches(word, list(options), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _parse_ref(stage: str, name: str, text: Any) -> InputRef:
    if not isinstance(text, str) or "." not in text:
        raise PipelineError(f"stage '{stage}': input '{name}' must be 'source.NAME' or 'STAGE.OUTPUT', got {text!r}")
    head, tail = text.split(".", 1)
    return InputRef("source", tail) if head == "source" else InputRef("stage", head, tail)


def load_pipeline(path: str | Path) -> Pipeline:
    """Load and validate a pipeline file; check every stage function exists (:func:`check_object`)."""
    path = Path(path).resolve()
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise PipelineError(f"{path}: cannot read pipeline ({exc})") from exc
    if not isinstance(doc, dict) or not isinstance(doc.get("stages"), dict):
        raise PipelineError(f"{path}: expected a mapping with a 'stages' mapping")
    root = path.parent
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))   # test pipelines may keep their stage modules beside them

    sources: dict[str, SourceSpec] = {}
    for name, s in (doc.get("sources") or {}).items():
        if name in BUILTIN_SOURCES:
            raise PipelineError(f"{path}: source '{name}' is built into the engine")
        if not isinstance(s, dict) or "loader" not in s:
            raise PipelineError(f"{path}: source '{name}' needs a 'loader: module:function'")
        check_object(s["loader"], f"source '{name}': loader")
        sources[name] = SourceSpec(name, s.get("field", name), s["loader"], bool(s.get("required", False)),
                                   s.get("default"))

    stages: dict[str, StageSpec] = {}
    for name, s in doc["stages"].items():
        if name == "frames":
            raise PipelineError(f"{path}: stage name 'frames' is reserved for the engine's frame index")
        if not isinstance(s, dict):
            raise PipelineError(f"{path}: stage '{name}' must be a mapping")
        unknown = set(s) - STAGE_KEYS
        if unknown:
            k = sorted(unknown)[0]
            raise PipelineError(f"{path}: stage '{name}': unknown key '{k}'{_suggest(k, STAGE_KEYS)}")
        gran = s.get("granularity")
        if gran not in GRANULARITIES:
            raise PipelineError(f"{path}: stage '{name}': granularity must be one of {GRANULARITIES}, got {gran!r}")
        outputs = s.get("outputs") or {}
        if not outputs:
            raise PipelineError(f"{path}: stage '{name}' declares no outputs")
        for o, fmt in outputs.items():
            if fmt not in FORMATS:
                raise PipelineError(f"{path}: stage '{name}': output '{o}' has format {fmt!r}; expected one of {FORMATS}")
            if gran == "per_frame" and fmt not in ("parquet", "zarr"):
                raise PipelineError(f"{path}: stage '{name}': per-frame output '{o}' must be parquet or zarr")
        inputs = {k: _parse_ref(name, k, v) for k, v in (s.get("inputs") or {}).items()}
        code = []
        for c in s.get("code") or []:
            p = (root / c).resolve()
            if not p.is_file():
                raise PipelineError(f"{path}: stage '{name}': code file {c!r} does not exist")
            code.append(p)
        publish = list(s.get("publish") or [])
        for o in publish:
            if o not in outputs:
                raise PipelineError(f"{path}: stage '{name}': publishes unknown output '{o}'")
        volatile = bool(s.get("volatile", False))
        if volatile and gran != "global":
            raise PipelineError(f"{path}: stage '{name}': a volatile stage must be global")
        stages[name] = StageSpec(name, s.get("function", ""), gran, inputs, outputs,
                                 dict(s.get("params") or {}), code, publish, volatile)

    for st in stages.values():
        for iname, ref in st.inputs.items():
            where = f"{path}: stage '{st.name}': input '{iname}'"
            if ref.kind == "source":
                if ref.name not in BUILTIN_SOURCES and ref.name not in sources:
                    opts = list(BUILTIN_SOURCES) + list(sources)
                    raise PipelineError(f"{where}: unknown source '{ref.name}'{_suggest(ref.name, opts)}")
                if ref.name in PER_FRAME_SOURCES and not st.per_frame:
                    raise PipelineError(f"{where}: source '{ref.name}' exists per frame; stage is global")
                if ref.name == "run_records" and not st.volatile:
                    raise PipelineError(f"{where}: only a volatile stage may read run_records (they change every run)")
            else:
                up = stages.get(ref.name)
                if up is None:
                    raise PipelineError(f"{where}: unknown stage '{ref.name}'{_suggest(ref.name, stages)}")
                if up.volatile:
                    raise PipelineError(f"{where}: stage '{ref.name}' is volatile (not cached); nothing may read it")
                if ref.output not in up.outputs:
                    raise PipelineError(f"{where}: stage '{ref.name}' has no output '{ref.output}'"
                                        f"{_suggest(ref.output, up.outputs)}")
                if up.per_frame and not st.per_frame and up.outputs[ref.output] != "parquet":
                    raise PipelineError(f"{where}: a global stage can read only parquet outputs of per-frame stages")

    graph = {n: {r.name for r in s.inputs.values() if r.kind == "stage"} for n, s in stages.items()}
    try:
        order = list(graphlib.TopologicalSorter(graph).static_order())
    except graphlib.CycleError as exc:
        raise PipelineError(f"{path}: the stages form a cycle: {' -> '.join(exc.args[1])}") from None
    for st in stages.values():
        check_object(st.function, f"stage '{st.name}': function")
    return Pipeline(path, root, sources, {n: stages[n] for n in order})


def default_pipeline_path() -> Path:
    """The shipped pipeline.yaml (project root, beside the ``lampflow`` package)."""
    return Path(__file__).resolve().parent.parent / "pipeline.yaml"

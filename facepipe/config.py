"""Declarative configuration: ``pipeline.toml`` (dataset + stage chain) and ``stages/*.toml``.

Everything is validated on load; every problem is a :class:`ConfigError` naming the
file and the key. See the README ("Stage files") for the schema.
"""

from __future__ import annotations

import dataclasses
import glob as globlib
import importlib.util
import math
import re
import string
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from facepipe.errors import ConfigError

ITEM_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")

STAGE_KEYS = {"name", "doc", "per", "entry", "code", "min_items", "items", "inputs", "outputs", "params"}
PARAM_KEYS = {"type", "default", "doc", "min", "max"}
PIPELINE_KEYS = {"dataset", "pipeline", "params"}
PIPELINE_SECTION_KEYS = {"stages", "build_dir", "stages_dir", "executor", "scheduler", "worker_retries"}
EXECUTORS = ("processes", "dask")
DATASET_ENTRY_KEYS = {"path", "glob", "items"}
DATASET_KEYS = {"name": "the dataset's name", "units": "the scans' units: auto, m, cm or mm"}
GLOB_FIELDS = ("dir", "stem", "name")  # the fields of a glob collection's path templates
PARAM_TYPES: dict[str, tuple[type, ...]] = {
    "int": (int,),
    "float": (float, int),
    "bool": (bool,),
    "str": (str,),
    "list": (list,),
}


@dataclass(frozen=True)
class ParamSpec:
    """A typed stage parameter."""

    name: str
    type: str
    default: Any
    doc: str
    min: float | None = None  # int/float: smallest allowed value
    max: float | None = None  # int/float: largest allowed value


@dataclass(frozen=True)
class InputSpec:
    """A named stage input: ``kind`` is ``"dataset"``, ``"stage"`` or ``"file"``.

    ``ref`` is the dataset entry, the upstream stage or the project-relative path;
    ``field`` the dataset field (default ``"path"``) or the upstream output name.
    """

    name: str
    kind: str
    ref: str
    field: str = "path"
    optional: bool = False


@dataclass(frozen=True)
class StageSpec:
    """One ``stages/NAME.toml``."""

    path: Path
    name: str
    doc: str
    per: str  # "item" | "all"
    entry: str  # "module:function"
    code: tuple[str, ...]
    min_items: int
    items: tuple[str, str] | None  # ("function" | "dataset" | "stage", value) for per="item"
    inputs: dict[str, InputSpec]
    outputs: dict[str, str]
    params: dict[str, ParamSpec]
    absent: tuple[str, ...] = ()  # optional inputs from stages not in this chain: always None (see bind_to_chain)

    @property
    def upstream(self) -> set[str]:
        """Names of the stages this one reads from."""
        deps = {i.ref for i in self.inputs.values() if i.kind == "stage"}
        if self.items and self.items[0] == "stage":
            deps.update(self.item_stages)
        return deps

    @property
    def item_stages(self) -> tuple[str, ...]:
        """``items = { stage = ... }``: the stage(s) whose items this one runs on (a list = their union)."""
        if not self.items or self.items[0] != "stage":
            return ()
        value = self.items[1]
        return value if isinstance(value, tuple) else (value,)

    def entry_file(self) -> Path:
        """Source file of the entry module (found without importing it)."""
        module = self.entry.split(":", 1)[0]
        spec = importlib.util.find_spec(module)
        if spec is None or spec.origin is None:
            raise ConfigError(self.path, "entry", f"module {module!r} not found")
        return Path(spec.origin)


@dataclass(frozen=True)
class DatasetItem:
    """One member of a dataset collection: its files by field, and free-form ``meta``."""

    id: str
    files: dict[str, Path]
    meta: dict[str, Any]


@dataclass(frozen=True)
class DatasetEntry:
    """A dataset entry: a single file (``path``) or a collection of items."""

    name: str
    path: Path | None = None
    items: dict[str, DatasetItem] | None = None

    @property
    def is_collection(self) -> bool:
        return self.items is not None


@dataclass
class Pipeline:
    """A loaded, validated ``pipeline.toml`` with its stage chain in dependency order."""

    path: Path
    root: Path
    build_dir: Path
    dataset: dict[str, Any]
    entries: dict[str, DatasetEntry]
    stages: dict[str, StageSpec]  # in dependency order
    params: dict[str, dict[str, Any]] = field(default_factory=dict)  # resolved, per stage
    executor: str = "processes"  # [pipeline] executor: "processes" or "dask"
    scheduler: str | None = None  # [pipeline] scheduler: a Dask scheduler address (executor "dask")
    worker_retries: int = 1  # [pipeline] worker_retries: reruns of an item whose worker died

    def closure(self, targets: list[str]) -> list[str]:
        """``targets`` and everything upstream of them, in dependency order."""
        for t in targets:
            if t not in self.stages:
                raise ConfigError(self.path, "pipeline.stages", f"unknown stage {t!r}; the chain has: {', '.join(self.stages)}")
        wanted: set[str] = set()
        todo = list(targets)
        while todo:
            s = todo.pop()
            if s not in wanted:
                wanted.add(s)
                todo.extend(self.stages[s].upstream)
        return [s for s in self.stages if s in wanted]

    def downstream(self, stage: str) -> list[str]:
        """Stages that read ``stage``'s outputs, directly or not, in dependency order."""
        hit = {stage}
        for name, spec in self.stages.items():
            if spec.upstream & hit:
                hit.add(name)
        return [s for s in self.stages if s in hit and s != stage]


def _load_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(path, None, "file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, None, f"not valid TOML: {exc}") from None


def _check_keys(path: Path, where: str | None, table: dict, allowed: set[str]) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        key = f"{where}.{unknown[0]}" if where else unknown[0]
        raise ConfigError(path, key, f"unknown key; allowed here: {', '.join(sorted(allowed))}")


def check_param_value(path: Path, key: str, ptype: str, value: Any, spec: ParamSpec | None = None) -> Any:
    """Validate ``value`` against ``ptype`` (and ``spec``'s bounds); ints are accepted (and converted) for floats.

    Floats must be finite: ``nan`` and ``inf`` are TOML floats but no stage parameter's value.
    """
    ok = isinstance(value, PARAM_TYPES[ptype]) and not (ptype in ("int", "float") and isinstance(value, bool))
    if not ok:
        raise ConfigError(path, key, f"expected {ptype}, got {type(value).__name__} {value!r}")
    if ptype == "float":
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(path, key, f"expected a finite float, got {value!r}")
    if spec is not None and ptype in ("int", "float"):
        if spec.min is not None and value < spec.min:
            raise ConfigError(path, key, f"must be >= {spec.min:g}, got {value!r}")
        if spec.max is not None and value > spec.max:
            raise ConfigError(path, key, f"must be <= {spec.max:g}, got {value!r}")
    return value


def _require(path: Path, table: dict, key: str, types: tuple[type, ...], where: str | None = None) -> Any:
    full = f"{where}.{key}" if where else key
    if key not in table:
        raise ConfigError(path, full, "missing required key")
    value = table[key]
    if not isinstance(value, types):
        raise ConfigError(path, full, f"expected {' or '.join(t.__name__ for t in types)}, got {value!r}")
    return value


def load_stage(path: Path) -> StageSpec:
    """Parse and validate one stage file."""
    raw = _load_toml(path)
    _check_keys(path, None, raw, STAGE_KEYS)
    name = _require(path, raw, "name", (str,))
    if name != path.stem:
        raise ConfigError(path, "name", f"{name!r} must equal the file name {path.stem!r}")
    per = _require(path, raw, "per", (str,))
    if per not in ("item", "all"):
        raise ConfigError(path, "per", f"must be \"item\" or \"all\", got {per!r}")
    entry = _require(path, raw, "entry", (str,))
    if not re.fullmatch(r"[\w.]+:\w+", entry):
        raise ConfigError(path, "entry", f"must look like 'package.module:function', got {entry!r}")
    code = raw.get("code", [])
    if not (isinstance(code, list) and all(isinstance(c, str) for c in code)):
        raise ConfigError(path, "code", "must be a list of glob strings")
    for pattern in code:
        if pattern.endswith((".py", ".py*")):
            raise ConfigError(path, "code", f"{pattern!r}: Python modules are found from the entry module's "
                              "imports; list only non-Python files (kernels, data) here")
    min_items = raw.get("min_items", 1)
    if not isinstance(min_items, int) or isinstance(min_items, bool) or min_items < 0:
        raise ConfigError(path, "min_items", f"must be a non-negative integer, got {min_items!r}")

    items = None
    if per == "item":
        table = _require(path, raw, "items", (dict,))
        _check_keys(path, "items", table, {"function", "dataset", "stage"})
        if len(table) != 1:
            raise ConfigError(path, "items", "needs exactly one of: function, dataset, stage")
        (kind, value), = table.items()
        if kind == "stage" and isinstance(value, list) and value and all(isinstance(v, str) for v in value):
            value = tuple(value)   # the union of several stages' items (e.g. simulated and real scans)
        elif not isinstance(value, str):
            raise ConfigError(path, f"items.{kind}", f"expected a string, got {value!r}")
        items = (kind, value)
    elif "items" in raw:
        raise ConfigError(path, "items", 'only per = "item" stages have items')

    inputs = {}
    for iname, ref in raw.get("inputs", {}).items():
        key = f"inputs.{iname}"
        if not isinstance(ref, dict):
            raise ConfigError(path, key, "must be a table like { dataset = \"...\" }, { stage = \"...\", output = \"...\" } or { file = \"...\" }")
        _check_keys(path, key, ref, {"dataset", "stage", "file", "field", "output", "optional"})
        kinds = [k for k in ("dataset", "stage", "file") if k in ref]
        if len(kinds) != 1:
            raise ConfigError(path, key, "needs exactly one of: dataset, stage, file")
        kind = kinds[0]
        if kind == "stage" and "output" not in ref:
            raise ConfigError(path, f"{key}.output", "missing: which output of the stage")
        fld = ref.get("output") if kind == "stage" else ref.get("field", "path")
        inputs[iname] = InputSpec(iname, kind, ref[kind], fld, bool(ref.get("optional", False)))

    outputs = raw.get("outputs", {})
    if not outputs:
        raise ConfigError(path, "outputs", "a stage must declare at least one output")
    for oname, template in outputs.items():
        if not isinstance(template, str) or not template.startswith("build/"):
            raise ConfigError(path, f"outputs.{oname}", f"must be a path template under build/, got {template!r}")
        if (per == "item") != ("{item}" in template):
            need = "must contain" if per == "item" else "must not contain"
            raise ConfigError(path, f"outputs.{oname}", f"{need} {{item}} for per = \"{per}\"")

    params = {}
    for pname, p in raw.get("params", {}).items():
        key = f"params.{pname}"
        if not isinstance(p, dict):
            raise ConfigError(path, key, "must be a table with type, default, doc")
        _check_keys(path, key, p, PARAM_KEYS)
        ptype = _require(path, p, "type", (str,), key)
        if ptype not in PARAM_TYPES:
            raise ConfigError(path, f"{key}.type", f"unknown type {ptype!r}; one of {', '.join(PARAM_TYPES)}")
        if "default" not in p:
            raise ConfigError(path, f"{key}.default", "missing required key")
        bounds = {}
        for b in ("min", "max"):
            if b in p:
                if ptype not in ("int", "float"):
                    raise ConfigError(path, f"{key}.{b}", f"only int and float parameters have bounds, not {ptype}")
                bounds[b] = check_param_value(path, f"{key}.{b}", "float", p[b])
        spec = ParamSpec(pname, ptype, None, _require(path, p, "doc", (str,), key), **bounds)
        default = check_param_value(path, f"{key}.default", ptype, p["default"], spec)
        params[pname] = ParamSpec(pname, ptype, default, spec.doc, spec.min, spec.max)

    return StageSpec(path, name, _require(path, raw, "doc", (str,)), per, entry, tuple(code),
                     min_items, items, inputs, dict(outputs), params)


def _dataset_entry(path: Path, root: Path, name: str, raw: Any) -> DatasetEntry:
    """One ``[dataset.NAME]`` table; files must exist."""
    key = f"dataset.{name}"
    if not isinstance(raw, dict):
        raise ConfigError(path, key, "must be a table with path, glob or items")
    kinds = [k for k in ("path", "glob", "items") if k in raw]
    if len(kinds) != 1:
        raise ConfigError(path, key, "needs exactly one of: path (one file), glob (a collection), items (a list)")

    def existing(rel: str, where: str) -> Path:
        p = (root / rel).resolve()
        if not p.is_file():
            raise ConfigError(path, where, f"file not found: {rel}")
        return p

    if "path" in raw:
        _check_keys(path, key, raw, {"path"})
        return DatasetEntry(name, path=existing(raw["path"], f"{key}.path"))

    members: dict[str, DatasetItem] = {}
    if "items" in raw:
        _check_keys(path, key, raw, {"items"})
        if not isinstance(raw["items"], list):
            raise ConfigError(path, f"{key}.items", "must be a list of tables")
        for n, item in enumerate(raw["items"]):
            where = f"{key}.items[{n}]"
            if not isinstance(item, dict):
                raise ConfigError(path, where, "must be a table with id, path and other file fields")
            item_id = _require(path, item, "id", (str,), where)
            meta = item.get("meta", {})
            if not isinstance(meta, dict):
                raise ConfigError(path, f"{where}.meta", "must be a table")
            if "units" in meta:
                _check_units(path, f"{where}.meta.units", meta["units"])
            files = {}
            for fld, rel in item.items():
                if fld in ("id", "meta"):
                    continue
                if not isinstance(rel, str):
                    raise ConfigError(path, f"{where}.{fld}", f"file fields are paths; put other values under meta (got {rel!r})")
                files[fld] = existing(rel, f"{where}.{fld}")
            if "path" not in files:
                raise ConfigError(path, f"{where}.path", "missing required key")
            _add_member(path, where, members, DatasetItem(item_id, files, meta))
    else:
        templates = {k: v for k, v in raw.items() if k != "glob"}
        for fld, tpl in templates.items():
            _check_template(path, f"{key}.{fld}", tpl)
        for match in sorted(globlib.glob(str(root / raw["glob"]))):
            p = Path(match).resolve()
            files = {"path": p}
            for fld, tpl in templates.items():
                rel = tpl.format(dir=p.parent, stem=p.stem, name=p.name)
                files[fld] = existing(rel, f"{key}.{fld} (for {p.name})")
            _add_member(path, f"{key}.glob", members, DatasetItem(p.stem, files, {}))
        if not members:
            raise ConfigError(path, f"{key}.glob", f"matches no file: {raw['glob']}")
    return DatasetEntry(name, items=members)


def _check_template(path: Path, key: str, tpl: Any) -> None:
    """A glob collection's path template may use only ``{dir}``, ``{stem}``, ``{name}`` (no format specs)."""
    allowed = ", ".join(f"{{{f}}}" for f in GLOB_FIELDS)
    if not isinstance(tpl, str):
        raise ConfigError(path, key, f"must be a path template using {allowed}; got {tpl!r}")
    try:
        parsed = list(string.Formatter().parse(tpl))
    except ValueError as exc:
        raise ConfigError(path, key, f"bad template {tpl!r}: {exc} (write {{{{ and }}}} for literal braces)") from None
    for _text, fld, spec, conversion in parsed:
        if fld is None:
            continue
        if fld not in GLOB_FIELDS:
            raise ConfigError(path, key, f"template {tpl!r} uses {{{fld}}}; the fields are {allowed}")
        if spec or conversion:
            raise ConfigError(path, key, f"template {tpl!r}: {{{fld}}} takes no format spec or conversion")


def _check_units(path: Path, key: str, value: Any) -> None:
    from facepipe.io.units import UNIT_SCALES

    allowed = ("auto", *UNIT_SCALES)
    if value not in allowed:
        raise ConfigError(path, key, f"unknown units {value!r}; one of {', '.join(allowed)}")


def _check_dataset_keys(path: Path, dataset: Any) -> None:
    """``[dataset]``: tables are entries; the plain keys are :data:`DATASET_KEYS` (a typo is an error)."""
    if not isinstance(dataset, dict):
        raise ConfigError(path, "dataset", "must be a table")
    for k, v in dataset.items():
        if isinstance(v, dict):
            continue
        if k not in DATASET_KEYS:
            known = "; ".join(f"{n} ({d})" for n, d in DATASET_KEYS.items())
            raise ConfigError(path, f"dataset.{k}", f"unknown key; plain keys here: {known}; "
                              "tables [dataset.NAME] are files or collections")
        if k == "units":
            _check_units(path, "dataset.units", v)
        elif not isinstance(v, str):
            raise ConfigError(path, f"dataset.{k}", f"expected a string, got {v!r}")


def _add_member(path: Path, where: str, members: dict, item: DatasetItem) -> None:
    if not ITEM_ID.match(item.id):
        raise ConfigError(path, where, f"item id {item.id!r} may hold only letters, digits, '.', '_', '-'")
    if item.id in members:
        raise ConfigError(path, where, f"duplicate item id {item.id!r}")
    members[item.id] = item


def _order(path: Path, stages: dict[str, StageSpec]) -> list[str]:
    """Topological order (stable w.r.t. the listed order); a cycle is an error."""
    order: list[str] = []
    state: dict[str, int] = {}

    def visit(name: str, chain: list[str]) -> None:
        if state.get(name) == 2:
            return
        if state.get(name) == 1:
            cycle = " -> ".join(chain[chain.index(name):] + [name])
            raise ConfigError(path, "pipeline.stages", f"stage dependency cycle: {cycle}")
        state[name] = 1
        for dep in sorted(stages[name].upstream):
            visit(dep, chain + [name])
        state[name] = 2
        order.append(name)

    for name in stages:
        visit(name, [])
    return order


def parse_overrides(pairs: list[str]) -> dict[str, dict[str, Any]]:
    """``["stage.param=value", ...]`` -> ``{stage: {param: value}}``; values are TOML (bare words are strings)."""
    out: dict[str, dict[str, Any]] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        stage, dot, param = key.strip().partition(".")
        if not (sep and dot and stage and param):
            raise ConfigError("--set", pair, "expected STAGE.PARAM=VALUE")
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text
        out.setdefault(stage, {})[param] = value
    return out


def load_pipeline(path: str | Path, build_dir: str | Path | None = None,
                  overrides: dict[str, dict[str, Any]] | None = None) -> Pipeline:
    """Load ``pipeline.toml`` and the stage files it names; validate everything.

    ``build_dir`` replaces ``[pipeline] build_dir``; ``overrides`` (``{stage: {param: value}}``)
    take precedence over the file's ``[params.STAGE]`` tables and are validated the same way.
    """
    path = Path(path).resolve()
    root = path.parent
    raw = _load_toml(path)
    _check_keys(path, None, raw, PIPELINE_KEYS)
    section = _require(path, raw, "pipeline", (dict,))
    _check_keys(path, "pipeline", section, PIPELINE_SECTION_KEYS)
    names = _require(path, section, "stages", (list,), "pipeline")
    stages_dir = root / section.get("stages_dir", "stages")
    build_dir = Path(build_dir).resolve() if build_dir else root / section.get("build_dir", "build")
    executor = section.get("executor", "processes")
    if executor not in EXECUTORS:
        raise ConfigError(path, "pipeline.executor", f"unknown executor {executor!r}; one of {', '.join(EXECUTORS)}")
    scheduler = section.get("scheduler")
    if scheduler is not None and not (isinstance(scheduler, str) and "://" in scheduler):
        raise ConfigError(path, "pipeline.scheduler", f"expected an address like \"tcp://HOST:8786\", got {scheduler!r}")
    retries = section.get("worker_retries", 1)
    if not isinstance(retries, int) or isinstance(retries, bool) or retries < 0:
        raise ConfigError(path, "pipeline.worker_retries", f"must be a non-negative integer, got {retries!r}")

    dataset = raw.get("dataset", {})
    _check_dataset_keys(path, dataset)
    entries = {k: _dataset_entry(path, root, k, v) for k, v in dataset.items() if isinstance(v, dict)}

    specs: dict[str, StageSpec] = {}
    for n, name in enumerate(names):
        if not isinstance(name, str):
            raise ConfigError(path, f"pipeline.stages[{n}]", f"expected a stage name, got {name!r}")
        if name in specs:
            raise ConfigError(path, f"pipeline.stages[{n}]", f"stage {name!r} listed twice")
        stage_file = stages_dir / f"{name}.toml"
        if not stage_file.is_file():
            raise ConfigError(path, f"pipeline.stages[{n}]", f"no stage file {stage_file}")
        specs[name] = load_stage(stage_file)

    specs = {name: bind_to_chain(spec, specs) for name, spec in specs.items()}
    for spec in specs.values():
        _check_references(spec, specs, entries)

    params_raw = dict(raw.get("params", {}))
    for sname, over in (overrides or {}).items():
        params_raw[sname] = {**params_raw.get(sname, {}), **over}
    params = {}
    for sname, over in params_raw.items():
        if sname not in specs:
            raise ConfigError(path, f"params.{sname}", f"no stage {sname!r} in the chain")
        if not isinstance(over, dict):
            raise ConfigError(path, f"params.{sname}", "must be a table of parameter values")
    for sname, spec in specs.items():
        over = params_raw.get(sname, {})
        for key in over:
            if key not in spec.params:
                raise ConfigError(path, f"params.{sname}.{key}", f"stage {sname} has no such parameter; it has: {', '.join(spec.params) or 'none'}")
        params[sname] = {
            p.name: check_param_value(path, f"params.{sname}.{p.name}", p.type, over[p.name], p) if p.name in over else p.default
            for p in spec.params.values()
        }

    ordered = {name: specs[name] for name in _order(path, specs)}
    return Pipeline(path, root, build_dir, dataset, entries, ordered, params, executor, scheduler, retries)


def bind_to_chain(spec: StageSpec, specs: dict[str, StageSpec]) -> StageSpec:
    """``spec`` as it runs in the chain ``specs``: of several item stages (``items = { stage =
    [...] }``) those in the chain, and optional inputs from stages not in the chain moved to
    ``absent`` (None for every item). So a chain of one's own scans (``import_scans``,
    ``cleanup``, ...) needs no simulated-scan stage. One item stage of a list must remain."""
    changes: dict[str, Any] = {}
    if spec.items and spec.items[0] == "stage" and isinstance(spec.items[1], tuple):
        kept = tuple(s for s in spec.items[1] if s in specs)
        if not kept:
            raise ConfigError(spec.path, "items.stage", f"none of the stages {', '.join(spec.items[1])} is in the pipeline chain")
        changes["items"] = ("stage", kept)
    gone = [n for n, inp in spec.inputs.items() if inp.kind == "stage" and inp.optional and inp.ref not in specs]
    if gone:
        changes["inputs"] = {n: inp for n, inp in spec.inputs.items() if n not in gone}
        changes["absent"] = tuple(gone)
    return dataclasses.replace(spec, **changes) if changes else spec


def _check_references(spec: StageSpec, specs: dict[str, StageSpec], entries: dict[str, DatasetEntry]) -> None:
    def stage_ref(key: str, name: str) -> StageSpec:
        if name not in specs:
            raise ConfigError(spec.path, key, f"stage {name!r} is not in the pipeline chain")
        return specs[name]

    if spec.items:
        kind, value = spec.items
        key = f"items.{kind}"
        if kind == "dataset":
            if value not in entries or not entries[value].is_collection:
                raise ConfigError(spec.path, key, f"no dataset collection {value!r} in pipeline.toml")
        elif kind == "stage":
            for name in spec.item_stages:
                if stage_ref(key, name).per != "item":
                    raise ConfigError(spec.path, key, f"stage {name!r} is per = \"all\" and has no items")
        elif not re.fullmatch(r"[\w.]+:\w+", value):
            raise ConfigError(spec.path, key, f"must look like 'package.module:function', got {value!r}")
    for inp in spec.inputs.values():
        key = f"inputs.{inp.name}"
        if inp.kind == "stage":
            up = stage_ref(key, inp.ref)
            if inp.field not in up.outputs:
                raise ConfigError(spec.path, f"{key}.output", f"stage {inp.ref!r} has no output {inp.field!r}; it has: {', '.join(up.outputs)}")
        elif inp.kind == "dataset":
            if inp.ref not in entries:
                raise ConfigError(spec.path, key, f"no dataset entry {inp.ref!r} in pipeline.toml")
            entry = entries[inp.ref]
            if entry.is_collection and not inp.optional:
                missing = [i.id for i in entry.items.values() if inp.field not in i.files]
                if missing:
                    raise ConfigError(spec.path, key, f"dataset {inp.ref!r} items {missing} have no field {inp.field!r}")
            elif not entry.is_collection and inp.field != "path":
                raise ConfigError(spec.path, f"{key}.field", f"dataset entry {inp.ref!r} is a single file")

"""The stage runner: decides what is stale, runs it in dependency order, records manifests.

An item (one job of a stage: a scan, an image, or the single job of a ``per = "all"``
stage) is up to date when the digest of its *key* — the content hashes of its input
files, its parameters, its stage's code and its output templates — equals the digest
recorded in its manifest and its outputs exist. Anything else runs. Outputs are
written to temporary files and renamed into place before the manifest is written, so
a run killed at any moment leaves complete files only, and the next run redoes just
the items without a current manifest. A failing item is quarantined (error, traceback
and digest recorded under ``build/.facepipe/failed/``) and the others go on.

A stage's code is its stage file, every project module its entry module reaches by
imports (found with :mod:`facepipe.codehash`, so the list cannot go stale), the data
files those modules read (``kernels/*.cl``) and the non-Python files its ``code``
globs name.

Items run in this process (``-j 1``), in a pool of worker processes, or on Dask
(:mod:`facepipe.dask_executor`); whatever runs them, the client decides every digest
and every temporary path, so workers need no state. A worker that dies mid-item
(OOM killer, ``kill -9``, a crash in native code) costs that item a retry, then a
quarantine record ("worker died", with the signal); the other items go on. SIGTERM
stops a run like Ctrl-C: in-flight items are abandoned, their temporary files
removed, and the exit status is 143. Disk full, a read-only build directory or a
failure record that cannot be written stop the run with one line naming the path.

State lives under ``build/.facepipe/``: ``manifest/STAGE/ITEM.json`` (output paths
relative to the build directory, so a moved or copied build directory stays
current), ``failed/STAGE/ITEM.json``, ``running/STAGE/ITEM.json`` (which worker
process holds an item, while it runs), ``hashes.json`` (content-hash cache keyed by
size, mtime, inode and ctime) and ``lock``. Per-item logs go to
``build/logs/STAGE/ITEM.log``.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import errno
import fcntl
import glob as globlib
import hashlib
import importlib
import json
import logging
import multiprocessing
import os
import secrets
import signal
import socket
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

from facepipe import PROJECT_ROOT
from facepipe.atomic import TMP_PREFIX, write_text
from facepipe.codehash import data_files, entry_roots, module_closure
from facepipe.config import ITEM_ID, Pipeline, StageSpec
from facepipe.errors import ConfigError, FacepipeError, RunStopped, Terminated
from facepipe.workers import pocl_threads_per_worker

ALL = "_all"  # the item name of a per = "all" stage's single job
EXIT_FAILED_ITEMS = 3
EXIT_TERMINATED = 143  # 128 + SIGTERM

# errno values that say the build directory cannot take writes: the run stops (no item is to blame).
FATAL_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS}
# ... and these, when the path is inside the build directory.
FATAL_IN_BUILD_ERRNOS = {errno.EACCES, errno.EPERM}


# ---------------------------------------------------------------- build-dir layout


@dataclass(frozen=True)
class BuildDir:
    """Paths of the runner's state inside a build directory."""

    root: Path

    @property
    def state(self) -> Path:
        return self.root / ".facepipe"

    def manifest(self, stage: str, item: str) -> Path:
        return self.state / "manifest" / stage / f"{item}.json"

    def failed(self, stage: str, item: str) -> Path:
        return self.state / "failed" / stage / f"{item}.json"

    def running(self, stage: str, item: str) -> Path:
        return self.state / "running" / stage / f"{item}.json"

    def log(self, stage: str, item: str) -> Path:
        return self.root / "logs" / stage / f"{item}.log"

    def output(self, manifest: dict, name: str) -> Path:
        """Absolute path of output ``name`` recorded (relative to the build directory) in ``manifest``."""
        return self.root / manifest["outputs"][name]

    def check_writable(self) -> None:
        """Create the state folder and probe a write; a clear :class:`RunStopped` when impossible."""
        self.check_is_dir()
        try:
            self.state.mkdir(parents=True, exist_ok=True)
            probe = self.state / f"{TMP_PREFIX}probe-{os.getpid()}"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as exc:
            where = exc.filename or self.state
            raise RunStopped(f"cannot write to the build directory {self.root}: {where}: "
                             f"{exc.strerror or exc}") from None

    def check_is_dir(self) -> None:
        if self.root.exists() and not self.root.is_dir():
            raise RunStopped(f"the build directory {self.root} is not a directory (does --build-dir name a file?)")


def read_record(path: Path) -> dict | None:
    """A manifest or failure record, or None when absent or unreadable (then: not done)."""
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, NotADirectoryError, json.JSONDecodeError, UnicodeDecodeError):
        return None


# ---------------------------------------------------------------- hashing


class HashCache:
    """sha256 of files, cached in ``build/.facepipe/hashes.json``.

    A cached digest is trusted while the file's size, mtime (ns), inode and ctime (ns)
    are all unchanged. ctime cannot be set from user space, so a file rewritten in place
    with its old size and mtime restored (``cp -p``, ``touch -r``) is hashed again; a
    file whose contents change with none of those four changing (a raw block device
    write, a clock set back across a write on some file systems) is not noticed.
    """

    def __init__(self, path: Path):
        self.path = path
        self.entries: dict[str, list] = read_record(path) or {}
        self.dirty = False

    def file(self, path: Path) -> str:
        try:
            st = path.stat()
            stamp = [st.st_size, st.st_mtime_ns, st.st_ino, st.st_ctime_ns]
            key = str(path)
            hit = self.entries.get(key)
            if hit and hit[:4] == stamp:
                return hit[4]
            h = hashlib.sha256()
            with open(path, "rb") as fh:
                for chunk in iter(lambda: fh.read(1 << 20), b""):
                    h.update(chunk)
        except OSError as exc:
            raise FacepipeError(f"{path}: cannot read: {exc.strerror or exc}") from None
        digest = h.hexdigest()
        self.entries[key] = [*stamp, digest]
        self.dirty = True
        return digest

    def save(self, strict: bool = True) -> None:
        """Write the cache (when it changed), dropping entries of files that are gone.

        ``strict=False``: a cache that cannot be written (read-only or full build
        directory) is skipped silently; it only saves hashing time.
        """
        if self.dirty:
            self.entries = {k: v for k, v in self.entries.items() if os.path.exists(k)}
            try:
                write_text(self.path, json.dumps(self.entries))
            except OSError:
                if strict:
                    raise
                return
            self.dirty = False


def digest_of(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


def _rel(path: Path, roots: Iterable[Path]) -> str:
    for root in roots:
        with contextlib.suppress(ValueError):
            return str(path.relative_to(root))
    return str(path)


def code_files(spec: StageSpec, root: Path) -> list[Path]:
    """The files a stage's code hash covers: stage file, reached modules, their data files, ``code`` globs.

    ``root`` is the pipeline's directory (searched for modules before the project).
    """
    module = spec.entry.split(":", 1)[0]
    roots = entry_roots(module, (root,))
    try:
        modules = module_closure(module, roots)
    except ModuleNotFoundError:
        raise ConfigError(spec.path, "entry", f"module {module!r} not found") from None
    files = {spec.path, *modules.values(), *data_files(modules)}
    for pattern in spec.code:
        matched = [Path(m) for m in globlib.glob(str(PROJECT_ROOT / pattern), recursive=True)]
        if not matched:
            raise ConfigError(spec.path, "code", f"glob {pattern!r} matches no file under {PROJECT_ROOT}")
        python = [m for m in matched if m.suffix == ".py"]
        if python:
            raise ConfigError(spec.path, "code", f"glob {pattern!r} matches Python files ({python[0].name}, ...): "
                              "modules are found from the entry module's imports; list only other files here")
        files.update(matched)
    return sorted(files)


def code_hash(spec: StageSpec, hashes: HashCache, root: Path) -> tuple[str, dict[str, str]]:
    """(digest, {file relative to the project or pipeline root: sha256}) of :func:`code_files`."""
    roots = (PROJECT_ROOT, root)
    table = {_rel(f, roots): hashes.file(f) for f in code_files(spec, root)}
    return digest_of(sorted(table.items())), table


# ---------------------------------------------------------------- the stage context


@dataclass(kw_only=True)
class StageContext:
    """What a stage's ``run(ctx)`` gets. ``outputs`` are temporary paths; see the README."""

    stage: str
    item: str | None
    params: dict[str, Any]
    inputs: dict[str, Any]
    outputs: dict[str, Path]
    final_outputs: dict[str, Path]
    item_meta: dict[str, Any]
    dataset: dict[str, Any]
    log: logging.Logger
    left_out: list[str] = field(default_factory=list)
    show_progress: bool = False

    def progress(self, iterable: Iterable, total: int | None = None, desc: str | None = None) -> Iterable:
        """Wrap a long loop in a progress bar (shown when running in the foreground on a terminal)."""
        if not self.show_progress:
            return iterable
        from tqdm import tqdm

        return tqdm(iterable, total=total, desc=desc or f"{self.stage} {self.item or ''}".strip(), leave=False)


# ---------------------------------------------------------------- jobs


@dataclass(kw_only=True)
class Job:
    """One item to run; picklable, so it can go to a worker process or a Dask worker.

    Everything is decided on the client: ``digest``, ``key``, and ``tmp_outputs`` (the
    temporary paths beside the final ones, so the client can remove them when a worker
    dies or the run is stopped).
    """

    stage: str
    entry: str
    item: str
    per: str
    inputs: dict[str, Any]
    final_outputs: dict[str, Path]
    tmp_outputs: dict[str, Path]
    params: dict[str, Any]
    dataset: dict[str, Any]
    item_meta: dict[str, Any]
    key: dict[str, Any]
    digest: str
    code_files: dict[str, str]
    build: BuildDir
    sys_path: str
    left_out: list[str] = field(default_factory=list)
    show_progress: bool = False
    mark_running: bool = False  # write build/.facepipe/running/STAGE/ITEM.json (process pool)

    def context(self, log: logging.Logger) -> StageContext:
        return StageContext(stage=self.stage, item=None if self.per == "all" else self.item, params=self.params,
                            inputs=self.inputs, outputs=self.tmp_outputs, final_outputs=self.final_outputs,
                            item_meta=self.item_meta, dataset=self.dataset, log=log, left_out=self.left_out,
                            show_progress=self.show_progress)

    def remove_temporaries(self) -> None:
        for p in self.tmp_outputs.values():
            with contextlib.suppress(OSError):
                p.unlink()


@dataclass
class JobResult:
    """What became of one job. ``fatal``: the run must stop (the message says why and where)."""

    stage: str
    item: str
    ok: bool
    seconds: float
    error: str | None = None
    fatal: str | None = None


def temp_outputs(final: dict[str, Path]) -> dict[str, Path]:
    """Temporary paths beside ``final``'s, one random token per job; the suffix is kept."""
    token = secrets.token_hex(4)
    return {n: p.parent / f"{TMP_PREFIX}{token}-{p.name}" for n, p in final.items()}


def _item_logger(job: Job) -> tuple[logging.Logger, logging.Handler]:
    path = job.build.log(job.stage, job.item)
    path.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(path, mode="w")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    log = logging.getLogger(f"facepipe.stage.{job.stage}.{job.item}")
    log.setLevel(logging.INFO)
    log.propagate = False
    log.addHandler(handler)
    return log, handler


def resolve_entry(entry: str) -> Callable:
    module, func = entry.split(":")
    return getattr(importlib.import_module(module), func)


def _os_error(exc: BaseException) -> OSError | None:
    """The first OSError in ``exc``'s cause/context chain (a stage may wrap one)."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, OSError):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


def fatal_reason(exc: BaseException, job: Job) -> str | None:
    """A one-line reason when ``exc`` says the build directory takes no writes, else None."""
    err = _os_error(exc)
    if err is None or err.errno is None:
        return None
    path = str(err.filename) if err.filename else None
    in_build = path is not None and os.path.abspath(path).startswith(str(job.build.root) + os.sep)
    if err.errno in FATAL_ERRNOS or (err.errno in FATAL_IN_BUILD_ERRNOS and in_build):
        # an error without a file name (a plain write()) is most likely the stage's own output
        shown = path or str(next(iter(job.final_outputs.values())).parent)
        for name, tmp in job.tmp_outputs.items():  # say the file the user knows, not the temporary
            if shown == str(tmp):
                shown = str(job.final_outputs[name])
        return f"{shown}: {err.strerror or err} (while running {job.stage}/{job.item})"
    return None


# Set in worker processes by _worker_init: signals then end the worker after its item is cleaned up.
_IN_WORKER = False
_IN_JOB = False


def execute(job: Job) -> JobResult:
    """Run one job: call the stage, rename its outputs into place, write the manifest.

    On failure, the temporary files are removed and a failure record is written; the
    previous outputs and manifest (if any) stay as they were. Errors that say the build
    directory takes no writes (disk full, read-only) give a ``fatal`` result instead of
    a quarantine, as does a failure record that cannot be written.
    """
    global _IN_JOB
    if job.sys_path not in sys.path:
        sys.path.insert(0, job.sys_path)
    start = time.time()
    log = handler = None
    _IN_JOB = True
    try:
        try:
            if job.mark_running:
                write_text(job.build.running(job.stage, job.item),
                           json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "started": start}))
            for p in job.tmp_outputs.values():
                p.parent.mkdir(parents=True, exist_ok=True)
            log, handler = _item_logger(job)
            log.info("running %s %s (digest %s, pid %d on %s)", job.stage, job.item, job.digest[:12],
                     os.getpid(), socket.gethostname())
            numbers = resolve_entry(job.entry)(job.context(log))
            missing = [n for n, p in job.tmp_outputs.items() if not p.is_file()]
            if missing:
                raise FacepipeError(f"stage {job.stage} did not write its declared output(s): {', '.join(missing)}")
            for name, p in job.tmp_outputs.items():
                os.replace(p, job.final_outputs[name])
            seconds = time.time() - start
            manifest = {
                "stage": job.stage, "item": job.item, "digest": job.digest, "key": job.key,
                "outputs": {n: str(p.relative_to(job.build.root)) for n, p in job.final_outputs.items()},
                "code_files": job.code_files, "numbers": numbers or {}, "seconds": round(seconds, 3),
                "left_out": job.left_out, "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
            }
            write_text(job.build.manifest(job.stage, job.item), json.dumps(manifest, indent=1, default=str))
            with contextlib.suppress(FileNotFoundError):
                job.build.failed(job.stage, job.item).unlink()
            log.info("done in %.2f s", seconds)
            return JobResult(job.stage, job.item, True, seconds)
        except BaseException as exc:
            job.remove_temporaries()
            if isinstance(exc, (KeyboardInterrupt, SystemExit)):
                if log is not None:
                    log.error("interrupted (%s); temporary files removed", type(exc).__name__)
                raise
            return _failed(job, exc, start, log)
    finally:
        _IN_JOB = False
        if job.mark_running:
            with contextlib.suppress(OSError):
                job.build.running(job.stage, job.item).unlink()
        if handler is not None:
            log.removeHandler(handler)
            handler.close()


def _failed(job: Job, exc: BaseException, start: float, log: logging.Logger | None) -> JobResult:
    seconds = time.time() - start
    fatal = fatal_reason(exc, job)
    message = str(exc) if isinstance(exc, FacepipeError) else f"{type(exc).__name__}: {exc}"
    tb = traceback.format_exc()
    if log is not None:
        with contextlib.suppress(OSError):
            log.error("failed: %s\n%s", message, tb)
    if fatal:
        return JobResult(job.stage, job.item, False, seconds, message, fatal=fatal)
    record = {"stage": job.stage, "item": job.item, "digest": job.digest, "key": job.key,
              "error": message, "traceback": tb, "finished": time.strftime("%Y-%m-%dT%H:%M:%S")}
    try:
        write_text(job.build.failed(job.stage, job.item), json.dumps(record, indent=1, default=str))
    except OSError as err:
        return JobResult(job.stage, job.item, False, seconds, message,
                         fatal=f"{job.stage}/{job.item} failed ({message}) and its failure record could not be "
                               f"written: {err.filename or job.build.failed(job.stage, job.item)}: "
                               f"{err.strerror or err}")
    return JobResult(job.stage, job.item, False, seconds, message)


def write_worker_death(job: Job, what: str) -> str | None:
    """Quarantine ``job`` because its worker died (``what`` says how); None, or why the record failed."""
    job.remove_temporaries()
    record = {"stage": job.stage, "item": job.item, "digest": job.digest, "key": job.key,
              "error": what, "traceback": "", "finished": time.strftime("%Y-%m-%dT%H:%M:%S")}
    try:
        write_text(job.build.failed(job.stage, job.item), json.dumps(record, indent=1, default=str))
    except OSError as err:
        return f"{err.filename}: {err.strerror or err}"
    return None


def _signal_exit(signum, frame) -> None:
    """Worker processes: a signal inside an item unwinds it (temporaries removed); idle, just exit."""
    if _IN_JOB:
        raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()
    os._exit(128 + signum)


def _worker_init(pocl_threads: int | None = None) -> None:
    """Workers die with the runner (Linux); SIGINT/SIGTERM end them once their item is cleaned up.

    ``pocl_threads``: PoCL kernel threads for this worker (:mod:`facepipe.workers`), so that the
    pool's workers together start about one per core.
    """
    global _IN_WORKER
    _IN_WORKER = True
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL("libc.so.6").prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    signal.signal(signal.SIGTERM, _signal_exit)
    signal.signal(signal.SIGINT, _signal_exit)
    from facepipe.workers import limit_pocl_threads, single_thread_blas

    single_thread_blas()
    if pocl_threads:
        limit_pocl_threads(pocl_threads)


def execute_in_worker(job: Job) -> JobResult:
    """:func:`execute` in a pool worker: a signal during the item ends the worker after clean-up."""
    try:
        return execute(job)
    except KeyboardInterrupt as exc:
        os._exit(128 + (signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT))


def describe_exit(code: int | None) -> str:
    """``"killed by signal 9 (SIGKILL)"`` / ``"exit status 1"`` / ``"exit status unknown"``."""
    if code is None:
        return "exit status unknown"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = "?"
        hint = "; out of memory? see `dmesg`" if -code == signal.SIGKILL else ""
        return f"killed by signal {-code} ({name}{hint})"
    return f"exit status {code}"


# ---------------------------------------------------------------- planning


@dataclass
class ItemPlan:
    """The state of one item: ``done``, ``run`` (stale/missing/failed, or forced) or ``blocked``."""

    stage: str
    item: str
    state: str
    reason: str
    job: Job | None = None
    failed_error: str | None = None


def _stale_reason(key: dict, manifest: dict | None, failed: dict | None, digest: str,
                  code_table: dict[str, str]) -> str:
    if failed and failed.get("digest") == digest:
        return f"failed before: {failed.get('error')}"
    if manifest is None:
        return "not built yet"
    old = manifest.get("key", {})
    reasons = []
    if old.get("code") != key["code"]:
        old_files = manifest.get("code_files") or {}
        changed = sorted(f for f in set(old_files) | set(code_table) if old_files.get(f) != code_table.get(f))
        shown = f": {', '.join(changed[:3])}" + (f" and {len(changed) - 3} more" if len(changed) > 3 else "")
        reasons.append("code changed" + (shown if old_files and changed else ""))
    if old.get("params") != key["params"]:
        changed = sorted(k for k in set(old.get("params", {})) | set(key["params"])
                         if old.get("params", {}).get(k) != key["params"].get(k))
        reasons.append(f"params changed: {', '.join(changed)}")
    old_inputs = old.get("inputs", {})
    changed = sorted(k for k in set(old_inputs) | set(key["inputs"]) if old_inputs.get(k) != key["inputs"].get(k))
    if changed:
        reasons.append(f"inputs changed: {', '.join(changed)}")
    if old.get("outputs") != key["outputs"]:
        reasons.append("output paths changed")
    return "; ".join(reasons) or "stale"


class Runner:
    """Plans and runs a :class:`~facepipe.config.Pipeline` over its build directory.

    ``executor``: ``"processes"`` (this process for ``jobs = 1``, else a pool of
    ``jobs`` worker processes) or ``"dask"`` (``scheduler``: a ``tcp://HOST:PORT``
    address, or None to start a local cluster of ``jobs`` worker processes for the run).
    ``retries``: how often an item whose worker died is run again before it is
    quarantined (default: the pipeline's ``[pipeline] worker_retries``).
    ``only_items``: restrict the per-item stages to these item ids (``run --items``);
    ``per = "all"`` stages built from per-item outputs are then not run (``--force``
    reruns only the named items).
    """

    def __init__(self, pipeline: Pipeline, jobs: int = 1, out=sys.stderr, executor: str | None = None,
                 scheduler: str | None = None, retries: int | None = None, only_items: Iterable[str] | None = None):
        self.p = pipeline
        self.only_items = set(only_items) if only_items else None  # run just these items of per-item stages
        self.build = BuildDir(pipeline.build_dir)
        self.build.check_is_dir()
        self.jobs = max(1, jobs)
        self.out = out
        self.executor = executor or ("dask" if scheduler else pipeline.executor)
        self.scheduler = scheduler or pipeline.scheduler
        self.retries = pipeline.worker_retries if retries is None else retries
        self.hashes = HashCache(self.build.state / "hashes.json")
        self._code: dict[str, tuple[str, dict[str, str]]] = {}
        self._plans: dict[str, list[ItemPlan]] = {}  # unforced plans, dropped when a stage runs
        self._dask = None  # facepipe.dask_executor.DaskExecutor, opened for the first stage with work
        self._pool = None  # the run's ProcessPoolExecutor (-j N), started for the first stage with work
        self.submitted = 0  # items handed to an executor in this runner's runs (0: a no-op rerun)

    # -- resolution

    def done_items(self, stage: str) -> dict[str, dict]:
        """Items of ``stage`` whose manifest is current (as planned right now): item -> manifest."""
        return {pl.item: read_record(self.build.manifest(stage, pl.item)) for pl in self.plan_stage(stage) if pl.state == "done"}

    def item_list(self, spec: StageSpec) -> list[str]:
        if spec.per == "all":
            return [ALL]
        kind, value = spec.items
        if kind == "dataset":
            items = list(self.p.entries[value].items)
        elif kind == "stage":
            items = list(dict.fromkeys(i for name in spec.item_stages for i in self.done_items(name)))
        else:
            try:
                items = list(resolve_entry(value)(dict(self.p.params[spec.name])))
            except FacepipeError:
                raise
            except Exception as exc:
                raise ConfigError(spec.path, "items.function", f"{value} failed: {type(exc).__name__}: {exc}") from exc
        for item in items:
            if not isinstance(item, str) or not ITEM_ID.match(item) or item == ALL:
                raise ConfigError(spec.path, "items", f"bad item id {item!r}: use letters, digits, '.', '_', '-'")
        return items

    def possible_items(self, stage: str) -> set[str]:
        """Every item ``stage`` has with the datasets as they are now, whether its upstream items are done or not."""
        spec = self.p.stages[stage]
        if spec.per == "all":
            return {ALL}
        if spec.items[0] == "stage":
            return set().union(*(self.possible_items(s) for s in spec.item_stages))
        return set(self.item_list(spec))

    def _outputs(self, spec: StageSpec, item: str) -> dict[str, Path]:
        """Final output paths: the templates' ``build/`` is the pipeline's build directory."""
        return {name: self.p.build_dir / template.format(item=item)[len("build/"):]
                for name, template in spec.outputs.items()}

    def _file_input(self, ref: str) -> Path:
        """A ``{ file = ... }`` input: under the build directory when it starts with ``build/``, else the project's."""
        if ref.startswith("build/"):
            return self.p.build_dir / ref[len("build/"):]
        return (self.p.root / ref).resolve()

    def _resolve_inputs(self, spec: StageSpec, item: str, upstream_done: dict[str, dict]) -> tuple[dict, dict, str | None, list[str]]:
        """(paths by input, hashes by input, blocked reason or None, left-out items)."""
        paths: dict[str, Any] = {}
        hashes: dict[str, Any] = {}
        left_out: list[str] = []
        own_collection = spec.items[1] if spec.items and spec.items[0] == "dataset" else None
        out = self.build.output
        for inp in spec.inputs.values():
            if inp.kind == "file":
                p = self._file_input(inp.ref)
                if not p.is_file():
                    if inp.optional:
                        paths[inp.name] = hashes[inp.name] = None
                        continue
                    raise ConfigError(spec.path, f"inputs.{inp.name}.file", f"file not found: {p}")
                paths[inp.name], hashes[inp.name] = p, self.hashes.file(p)
            elif inp.kind == "dataset":
                entry = self.p.entries[inp.ref]
                if not entry.is_collection:
                    paths[inp.name], hashes[inp.name] = entry.path, self.hashes.file(entry.path)
                elif spec.per == "item" and inp.ref == own_collection:
                    p = entry.items[item].files.get(inp.field)
                    paths[inp.name], hashes[inp.name] = p, (self.hashes.file(p) if p else None)
                else:
                    files = {i.id: i.files[inp.field] for i in entry.items.values() if inp.field in i.files}
                    paths[inp.name] = files
                    hashes[inp.name] = {k: self.hashes.file(v) for k, v in files.items()}
            else:  # another stage's output
                up = self.p.stages[inp.ref]
                done = upstream_done[inp.ref]
                if up.per == "all":
                    if ALL not in done:
                        return paths, hashes, f"waiting for stage {inp.ref}", left_out
                    p = out(done[ALL], inp.field)
                    paths[inp.name], hashes[inp.name] = p, self.hashes.file(p)
                elif spec.per == "item":
                    if item not in done:
                        if inp.optional and item not in self._all_items_of(inp.ref):
                            paths[inp.name] = hashes[inp.name] = None   # that stage has no such item
                            continue
                        return paths, hashes, f"waiting for {inp.ref}/{item}", left_out
                    p = out(done[item], inp.field)
                    paths[inp.name], hashes[inp.name] = p, self.hashes.file(p)
                else:
                    files = {i: out(m, inp.field) for i, m in sorted(done.items())}
                    left_out += [i for i in self._all_items_of(inp.ref) if i not in done and i not in left_out]
                    if len(files) < max(spec.min_items, 1):
                        return paths, hashes, (f"only {len(files)} of {inp.ref}'s items are done "
                                               f"(min_items = {spec.min_items})"), left_out
                    paths[inp.name] = files
                    hashes[inp.name] = {k: self.hashes.file(v) for k, v in files.items()}
        for name in spec.absent:                   # an optional input from a stage not in this chain
            paths[name] = hashes[name] = None
        return paths, hashes, None, left_out

    def _all_items_of(self, stage: str) -> list[str]:
        return self.item_list(self.p.stages[stage])

    def plan_stage(self, stage: str, force: bool = False) -> list[ItemPlan]:
        """The state of every item of ``stage`` given what is on disk now (``force``: all run)."""
        if stage not in self._plans:
            self._plans[stage] = self._plan(stage)
        if not force:
            return self._plans[stage]
        return [ItemPlan(pl.stage, pl.item, "run", "forced", pl.job) if pl.state == "done" else pl
                for pl in self._plans[stage]]

    def _plan(self, stage: str) -> list[ItemPlan]:
        spec = self.p.stages[stage]
        if stage not in self._code:
            self._code[stage] = code_hash(spec, self.hashes, self.p.root)
        code_digest, code_table = self._code[stage]
        upstream_done = {u: self.done_items(u) for u in spec.upstream}
        plans = []
        items = self.item_list(spec)
        if self.only_items is not None and spec.per == "item":
            items = [i for i in items if i in self.only_items]
        for item in items:
            paths, in_hashes, blocked, left_out = self._resolve_inputs(spec, item, upstream_done)
            if blocked:
                plans.append(ItemPlan(stage, item, "blocked", blocked))
                continue
            final = self._outputs(spec, item)
            key = {"code": code_digest, "params": self.p.params[stage], "inputs": in_hashes,
                   "outputs": {n: str(p.relative_to(self.build.root)) for n, p in final.items()}, "item": item}
            digest = digest_of(key)
            manifest = read_record(self.build.manifest(stage, item))
            failed = read_record(self.build.failed(stage, item))
            current = manifest is not None and manifest.get("digest") == digest
            missing = [n for n, p in final.items() if not p.is_file()]
            meta = {}
            if spec.items and spec.items[0] == "dataset":
                meta = self.p.entries[spec.items[1]].items[item].meta
            job = Job(stage=stage, entry=spec.entry, item=item, per=spec.per, inputs=paths, final_outputs=final,
                      tmp_outputs=temp_outputs(final), params=self.p.params[stage], dataset=self.p.dataset,
                      item_meta=meta, key=key, digest=digest, code_files=code_table, build=self.build,
                      sys_path=str(self.p.root), left_out=left_out)
            if current and not missing:
                plans.append(ItemPlan(stage, item, "done", "up to date", job))
            else:
                if current:
                    reason = f"output missing: {', '.join(missing)}"
                else:
                    reason = _stale_reason(key, manifest, failed, digest, code_table)
                err = failed.get("error") if failed and failed.get("digest") == digest else None
                plans.append(ItemPlan(stage, item, "run", reason, job, err))
        return plans

    # -- running

    def clean_temporaries(self) -> int:
        """Remove temporary files and running markers left by a killed run (only while holding the lock)."""
        n = 0
        if self.p.build_dir.exists():
            for dirpath, _dirs, files in os.walk(self.p.build_dir):
                for f in files:
                    if f.startswith(TMP_PREFIX):
                        with contextlib.suppress(FileNotFoundError):
                            os.unlink(os.path.join(dirpath, f))
                            n += 1
        for marker in (self.build.state / "running").glob("*/*.json"):
            with contextlib.suppress(FileNotFoundError):
                marker.unlink()
        return n

    def run(self, targets: list[str] | None = None, force: bool = False, dry_run: bool = False) -> int:
        """Run ``targets`` (default: the whole chain) and what they need. Returns an exit code.

        SIGTERM is handled like Ctrl-C for the duration: :class:`~facepipe.errors.Terminated`
        (a ``KeyboardInterrupt``) unwinds the run, in-flight items are abandoned and their
        temporaries removed.
        """
        order = self.p.closure(targets) if targets else list(self.p.stages)
        forced = set(targets or order) if force else set()
        if self.only_items is not None:
            self._check_only_items(order)
            forced = {s for s in forced if self.p.stages[s].per == "item"}
        self.build.check_writable()
        with _sigterm_raises(), BuildLock(self.build.state / "lock"):
            removed = self.clean_temporaries()
            if removed:
                print(f"removed {removed} temporary file(s) left by an interrupted run", file=self.out)
            failures = 0
            clean = False
            try:
                for stage in order:
                    failures += self._run_stage(stage, stage in forced, dry_run)
                clean = True
            except KeyboardInterrupt:
                self._close_pool()  # workers stop first: then no temporary is being written
                self._close_dask()
                self.clean_temporaries()
                raise
            finally:
                self._close_pool()
                self._close_dask()
                self.hashes.save(strict=clean)
        if failures:
            print(f"{failures} item(s) failed and are quarantined; see `facepipe status` and build/logs/",
                  file=self.out)
            return EXIT_FAILED_ITEMS
        return 0

    def _reduces_items(self, stage: str) -> bool:
        """True for a ``per = "all"`` stage that is built from per-item stages' outputs (directly or further up)."""
        return self.p.stages[stage].per == "all" and any(
            self.p.stages[s].per == "item" for s in self.p.closure([stage]) if s != stage)

    def _check_only_items(self, order: list[str]) -> None:
        """Every ``--items`` id must be an item of some per-item stage of the run, or it is a typo."""
        known = set().union(*(self.possible_items(s) for s in order if self.p.stages[s].per == "item"))
        unknown = sorted(self.only_items - known)
        if unknown:
            stages = ", ".join(s for s in order if self.p.stages[s].per == "item") or "none"
            raise FacepipeError(f"--items: no per-item stage of this run ({stages}) has item(s) "
                                f"{', '.join(unknown)}; it has e.g. {', '.join(sorted(known)[:6])}")

    def _run_stage(self, stage: str, force: bool, dry_run: bool) -> int:
        if self.only_items is not None and self._reduces_items(stage):
            print(f"{stage}: not run (--items: a per = \"all\" stage is built from every item; "
                  "run it without --items)", file=self.out)
            return 0
        plans = self.plan_stage(stage, force)
        todo = [pl for pl in plans if pl.state == "run"]
        blocked = [pl for pl in plans if pl.state == "blocked"]
        n_done = len(plans) - len(todo) - len(blocked)
        if dry_run:
            print(f"{stage}: {len(todo)} to run, {n_done} up to date, {len(blocked)} waiting", file=self.out)
            for pl in todo + blocked:
                print(f"  {pl.item}: {pl.reason}", file=self.out)
            return 0
        for pl in blocked:
            print(f"{stage}/{pl.item}: skipped ({pl.reason})", file=self.out)
        if not todo:
            if plans and not blocked:
                print(f"{stage}: {len(plans)} up to date", file=self.out)
            return 0
        left_out = todo[0].job.left_out if self.p.stages[stage].per == "all" else []
        if left_out:
            print(f"{stage}: runs without {len(left_out)} item(s) that are not done: {', '.join(left_out)}",
                  file=self.out)
        try:
            results = self._execute_all(stage, [pl.job for pl in todo])
        finally:
            for s in [stage] + self.p.downstream(stage):
                self._plans.pop(s, None)
        failed = [r for r in results if not r.ok]
        for r in failed:
            print(f"{stage}/{r.item}: FAILED: {r.error}  (log: {self.build.log(stage, r.item)})", file=self.out)
        print(f"{stage}: ran {len(results) - len(failed)}, up to date {n_done}, failed {len(failed)}"
              f" ({sum(r.seconds for r in results):.1f} s of work)", file=self.out)
        return len(failed)

    def _execute_all(self, stage: str, jobs: list[Job]) -> list[JobResult]:
        from tqdm import tqdm

        tty = self.out.isatty() if hasattr(self.out, "isatty") else False
        bar = tqdm(total=len(jobs), desc=stage, unit="item", file=self.out, disable=not tty or len(jobs) < 2)
        results: list[JobResult] = []
        step = max(1, len(jobs) // 10)
        fatal: list[str] = []

        def finished(r: JobResult) -> None:
            if r.fatal:
                fatal.append(r.fatal)
                return
            results.append(r)
            bar.update()
            if not tty and len(jobs) >= 10 and len(results) % step == 0 and len(results) < len(jobs):
                print(f"{stage}: {len(results)}/{len(jobs)}", file=self.out, flush=True)

        def stop_requested() -> bool:
            return bool(fatal)

        self.submitted += len(jobs)
        try:
            if self.executor == "dask":
                self._dask_executor().run(jobs, finished, stop_requested)
            elif self.jobs == 1 or len(jobs) == 1:
                for job in jobs:
                    job.show_progress = tty
                    finished(execute(job))
                    if fatal:
                        break
            else:
                self._run_pool(jobs, finished, stop_requested)
        finally:
            bar.close()
        if fatal:
            raise RunStopped(f"{fatal[0]}; the run stopped (completed items are kept: free space or "
                             "fix the permissions, then rerun)")
        return results

    def _close_pool(self, cancel: bool = False) -> None:
        """Shut the run's worker pool down (waits for its workers to exit)."""
        if self._pool is not None:
            pool, self._pool = self._pool, None
            pool.shutdown(wait=True, cancel_futures=cancel)

    def _close_dask(self) -> None:
        if self._dask is not None:
            self._dask.close()
            self._dask = None

    def _dask_executor(self):
        if self._dask is None:
            from facepipe.dask_executor import DaskExecutor

            self._dask = DaskExecutor(self.scheduler, self.jobs, self.retries, out=self.out)
        return self._dask

    def _run_pool(self, jobs: list[Job], finished: Callable[[JobResult], None],
                  stop_requested: Callable[[], bool]) -> None:
        """Run ``jobs`` on a pool of worker processes; a pool broken by a dead worker is rebuilt.

        The item the dead worker held (its ``running`` marker names the worker's pid) is run
        again up to ``self.retries`` times, then quarantined with "worker died" and the
        signal; items that other workers lost when the pool was torn down are resubmitted.
        """
        pending = {id(j): j for j in jobs}
        deaths: dict[int, int] = {}
        blind_breaks = 0  # breaks in which no item could be blamed
        mp = multiprocessing.get_context("spawn")
        for job in jobs:
            job.mark_running = True
        while pending and not stop_requested():
            if self._pool is None:  # one pool for the whole run: workers keep their imports and kernels
                self._pool = cf.ProcessPoolExecutor(self.jobs, mp_context=mp, initializer=_worker_init,
                                                    initargs=(pocl_threads_per_worker(self.jobs),))
            pool = self._pool
            procs = getattr(pool, "_processes", None)  # pid -> Process (filled as workers start): exit codes
            if procs is None:
                procs = {}
            futures = {pool.submit(execute_in_worker, job): job for job in pending.values()}
            broken = False
            try:
                for fut in cf.as_completed(futures):
                    if fut.exception() is not None:
                        if isinstance(fut.exception(), cf.process.BrokenProcessPool):
                            broken = True
                            break
                        raise fut.exception()
                    job = futures[fut]
                    pending.pop(id(job))
                    finished(fut.result())
                    if stop_requested():
                        self._close_pool(cancel=True)
                        break
            except BaseException:
                self._pool = None
                # shutdown(wait=False) forgets the pool's manager thread, so a second shutdown
                # would not wait for it: join it here, or it may still be closing its wakeup pipe
                # when the interpreter's exit hook writes to it (a traceback after Ctrl-C/SIGTERM)
                manager = getattr(pool, "_executor_manager_thread", None)
                pool.shutdown(wait=False, cancel_futures=True)
                for p in list(procs.values()):
                    with contextlib.suppress(Exception):
                        p.terminate()  # SIGTERM: the worker removes its item's temporaries and exits
                if manager is not None:
                    manager.join(timeout=30)
                    if manager.is_alive():  # a worker ignored SIGTERM (stuck in C code): end it
                        for p in list(procs.values()):
                            with contextlib.suppress(Exception):
                                p.kill()
                        manager.join()
                for job in pending.values():
                    job.remove_temporaries()
                raise
            if not broken:
                for fut, job in futures.items():  # results delivered after a stop request
                    if id(job) in pending and fut.done() and not fut.cancelled() and fut.exception() is None:
                        pending.pop(id(job))
                        finished(fut.result())
                continue
            self._close_pool()
            for fut, job in futures.items():  # results that arrived before the break
                if id(job) in pending and fut.done() and not fut.cancelled() and fut.exception() is None:
                    pending.pop(id(job))
                    finished(fut.result())
            codes = {pid: proc.exitcode for pid, proc in procs.items()}
            blamed = False
            for job in list(pending.values()):
                marker = read_record(job.build.running(job.stage, job.item))
                if marker is None:
                    job.remove_temporaries()
                    continue  # not started, or cleaned up by its worker when the pool was torn down
                with contextlib.suppress(OSError):
                    job.build.running(job.stage, job.item).unlink()
                job.remove_temporaries()
                code = codes.get(marker.get("pid"))
                if code in (-signal.SIGTERM, 128 + signal.SIGTERM, 128 + signal.SIGINT):
                    continue  # torn down with the pool, not the cause
                blamed = True
                deaths[id(job)] = deaths.get(id(job), 0) + 1
                what = f"worker died ({describe_exit(code)}, pid {marker.get('pid')})"
                print(f"{job.stage}/{job.item}: {what}", file=self.out, flush=True)
                if deaths[id(job)] > self.retries:
                    pending.pop(id(job))
                    why = write_worker_death(job, what)
                    if why:
                        finished(JobResult(job.stage, job.item, False, 0.0, what,
                                           fatal=f"{job.stage}/{job.item}: {what}, and its failure record could "
                                                 f"not be written: {why}"))
                    else:
                        finished(JobResult(job.stage, job.item, False, 0.0, what))
            blind_breaks = 0 if blamed else blind_breaks + 1
            if blind_breaks > self.retries + 1:
                raise RunStopped(f"worker processes keep dying without holding an item "
                                 f"({', '.join(describe_exit(c) for c in codes.values())}); the run stopped")

    # -- pruning

    def orphans(self) -> list[tuple[str, str, list[Path]]]:
        """Items with state in the build directory that the pipeline no longer has: (stage, item, files).

        An item is an orphan when its stage left the pipeline or its id is not among
        :meth:`possible_items` (a scan removed from the dataset). ``files``: its outputs
        as its manifest records them, the manifest, failure record and log, where they exist.
        """
        possible = {stage: self.possible_items(stage) for stage in self.p.stages}
        kept = set()  # outputs a current item records: never removed, whatever an orphan's manifest says
        found: dict[tuple[str, str], list[Path]] = {}
        for kind in ("manifest", "failed"):
            for record in sorted((self.build.state / kind).glob("*/*.json")):
                stage, item = record.parent.name, record.stem
                current = item in possible.get(stage, ())
                manifest = read_record(record) if kind == "manifest" else None
                outputs = [self.build.root / rel for rel in (manifest or {}).get("outputs", {}).values()]
                if current:
                    kept.update(outputs)
                    continue
                files = found.setdefault((stage, item), [])
                files += outputs + [record]
        result = []
        for (stage, item), files in found.items():
            files = [f for f in dict.fromkeys(files + [self.build.log(stage, item)])
                     if f not in kept and f.is_file() and f.resolve().is_relative_to(self.build.root.resolve())]
            result.append((stage, item, files))
        return result

    def prune(self, dry_run: bool = False) -> list[tuple[str, str, list[Path]]]:
        """Remove the files of :meth:`orphans` (under the build lock); returns what was (or would be) removed."""
        if not self.build.state.is_dir():
            return []
        with BuildLock(self.build.state / "lock"):
            found = self.orphans()
            if not dry_run:
                for _stage, _item, files in found:
                    for f in files:
                        with contextlib.suppress(FileNotFoundError):
                            f.unlink()
        return found

    # -- status

    def status(self) -> list[dict]:
        """Per stage: counts of done / stale / failed / missing / waiting items, with reasons."""
        rows = []
        for stage in self.p.stages:
            plans = self.plan_stage(stage)
            row = {"stage": stage, "per": self.p.stages[stage].per, "done": 0, "stale": 0, "failed": 0,
                   "missing": 0, "waiting": 0, "items": []}
            for pl in plans:
                if pl.state == "done":
                    kind = "done"
                elif pl.state == "blocked":
                    kind = "waiting"
                elif pl.failed_error is not None:
                    kind = "failed"
                elif pl.reason == "not built yet":
                    kind = "missing"
                else:
                    kind = "stale"
                row[kind] += 1
                row["items"].append({"item": pl.item, "state": kind, "reason": pl.failed_error or pl.reason})
            rows.append(row)
        self.hashes.save(strict=False)  # status works on a read-only build directory
        return rows


# ---------------------------------------------------------------- signals and locking


@contextlib.contextmanager
def _sigterm_raises():
    """While running: SIGTERM raises :class:`Terminated` in the main thread (like SIGINT's KeyboardInterrupt)."""
    def handler(signum, frame):
        raise Terminated()

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


class BuildLock:
    """An exclusive ``flock`` on the build directory; the second run is told who holds it."""

    def __init__(self, path: Path):
        self.path = path
        self.fh = None

    def __enter__(self) -> "BuildLock":
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.fh = open(self.path, "a+")
        except OSError as exc:
            raise RunStopped(f"cannot write to the build directory: {exc.filename or self.path}: "
                             f"{exc.strerror or exc}") from None
        try:
            fcntl.flock(self.fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.fh.seek(0)
            holder = self.fh.read().strip() or "another process"
            self.fh.close()
            raise FacepipeError(f"the build directory {self.path.parent.parent} is in use by {holder}; "
                                "wait for that run to finish (or stop it)") from None
        self.fh.seek(0)
        self.fh.truncate()
        self.fh.write(f"pid {os.getpid()} on {socket.gethostname()} since {time.strftime('%H:%M:%S')}: "
                      f"{' '.join(sys.argv)}\n")
        self.fh.flush()
        return self

    def __exit__(self, *exc) -> None:
        with contextlib.suppress(OSError):
            self.fh.seek(0)
            self.fh.truncate()
        fcntl.flock(self.fh, fcntl.LOCK_UN)
        self.fh.close()

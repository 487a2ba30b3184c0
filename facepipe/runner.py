"""The stage runner: decides what is stale, runs it in dependency order, records manifests.

An item (one job of a stage: a scan, an image, or the single job of a ``per = "all"``
stage) is up to date when the digest of its *key* — the content hashes of its input
files, its parameters, its stage's code and its output templates — equals the digest
recorded in its manifest and its outputs exist. Anything else runs. Outputs are
written to temporary files and renamed into place before the manifest is written, so
a run killed at any moment leaves complete files only, and the next run redoes just
the items without a current manifest. A failing item is quarantined (error, traceback
and digest recorded under ``build/.facepipe/failed/``) and the others go on.

State lives under ``build/.facepipe/``: ``manifest/STAGE/ITEM.json``,
``failed/STAGE/ITEM.json``, ``hashes.json`` (content-hash cache keyed by size and
mtime) and ``lock``. Per-item logs go to ``build/logs/STAGE/ITEM.log``.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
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
from facepipe.config import ITEM_ID, Pipeline, StageSpec
from facepipe.errors import ConfigError, FacepipeError

ALL = "_all"  # the item name of a per = "all" stage's single job
EXIT_FAILED_ITEMS = 3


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

    def log(self, stage: str, item: str) -> Path:
        return self.root / "logs" / stage / f"{item}.log"


def read_record(path: Path) -> dict | None:
    """A manifest or failure record, or None when absent or unreadable (then: not done)."""
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
        return None


# ---------------------------------------------------------------- hashing


class HashCache:
    """sha256 of files, cached by (size, mtime_ns) in ``build/.facepipe/hashes.json``."""

    def __init__(self, path: Path):
        self.path = path
        self.entries: dict[str, list] = read_record(path) or {}
        self.dirty = False

    def file(self, path: Path) -> str:
        st = path.stat()
        key = str(path)
        hit = self.entries.get(key)
        if hit and hit[0] == st.st_size and hit[1] == st.st_mtime_ns:
            return hit[2]
        h = hashlib.sha256()
        with open(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
        digest = h.hexdigest()
        self.entries[key] = [st.st_size, st.st_mtime_ns, digest]
        self.dirty = True
        return digest

    def save(self) -> None:
        """Write the cache (when it changed), dropping entries of files that are gone."""
        if self.dirty:
            self.entries = {k: v for k, v in self.entries.items() if os.path.exists(k)}
            write_text(self.path, json.dumps(self.entries))
            self.dirty = False


def digest_of(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


def code_hash(spec: StageSpec, hashes: HashCache) -> str:
    """Hash of the stage file, its entry module and the files its ``code`` globs match."""
    files = {spec.path, spec.entry_file()}
    for pattern in spec.code:
        matched = globlib.glob(str(PROJECT_ROOT / pattern), recursive=True)
        if not matched:
            raise ConfigError(spec.path, "code", f"glob {pattern!r} matches no file under {PROJECT_ROOT}")
        files.update(Path(m) for m in matched)
    return digest_of(sorted((str(f.name), hashes.file(f)) for f in files))


# ---------------------------------------------------------------- the stage context


@dataclass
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


@dataclass
class Job:
    """One item to run; picklable, so it can go to a worker process."""

    stage: str
    entry: str
    item: str
    per: str
    inputs: dict[str, Any]
    final_outputs: dict[str, Path]
    params: dict[str, Any]
    dataset: dict[str, Any]
    item_meta: dict[str, Any]
    key: dict[str, Any]
    digest: str
    build: BuildDir
    sys_path: str
    left_out: list[str] = field(default_factory=list)
    show_progress: bool = False


@dataclass
class JobResult:
    stage: str
    item: str
    ok: bool
    seconds: float
    error: str | None = None


def _temp_outputs(final: dict[str, Path]) -> dict[str, Path]:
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


def execute(job: Job) -> JobResult:
    """Run one job: call the stage, rename its outputs into place, write the manifest.

    On failure, the temporary files are removed and a failure record is written; the
    previous outputs and manifest (if any) stay as they were.
    """
    if job.sys_path not in sys.path:
        sys.path.insert(0, job.sys_path)
    start = time.time()
    tmp = _temp_outputs(job.final_outputs)
    for p in tmp.values():
        p.parent.mkdir(parents=True, exist_ok=True)
    log, handler = _item_logger(job)
    ctx = StageContext(job.stage, None if job.per == "all" else job.item, job.params, job.inputs, tmp,
                       job.final_outputs, job.item_meta, job.dataset, log, job.left_out, job.show_progress)
    try:
        log.info("running %s %s (digest %s)", job.stage, job.item, job.digest[:12])
        numbers = resolve_entry(job.entry)(ctx)
        missing = [n for n, p in tmp.items() if not p.is_file()]
        if missing:
            raise FacepipeError(f"stage {job.stage} did not write its declared output(s): {', '.join(missing)}")
        for name, p in tmp.items():
            os.replace(p, job.final_outputs[name])
        seconds = time.time() - start
        manifest = {
            "stage": job.stage, "item": job.item, "digest": job.digest, "key": job.key,
            "outputs": {n: str(p) for n, p in job.final_outputs.items()},
            "numbers": numbers or {}, "seconds": round(seconds, 3), "left_out": job.left_out,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }
        write_text(job.build.manifest(job.stage, job.item), json.dumps(manifest, indent=1, default=str))
        with contextlib.suppress(FileNotFoundError):
            job.build.failed(job.stage, job.item).unlink()
        log.info("done in %.2f s", seconds)
        return JobResult(job.stage, job.item, True, seconds)
    except BaseException as exc:
        for p in tmp.values():
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
        if isinstance(exc, (KeyboardInterrupt, SystemExit)):
            raise
        message = str(exc) if isinstance(exc, FacepipeError) else f"{type(exc).__name__}: {exc}"
        tb = traceback.format_exc()
        log.error("failed: %s\n%s", message, tb)
        record = {"stage": job.stage, "item": job.item, "digest": job.digest, "key": job.key,
                  "error": message, "traceback": tb, "finished": time.strftime("%Y-%m-%dT%H:%M:%S")}
        write_text(job.build.failed(job.stage, job.item), json.dumps(record, indent=1, default=str))
        return JobResult(job.stage, job.item, False, time.time() - start, message)
    finally:
        log.removeHandler(handler)
        handler.close()


def _worker_init() -> None:
    """Workers die with the runner (Linux) and leave SIGINT handling to their job code."""
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL("libc.so.6").prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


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


def _stale_reason(key: dict, manifest: dict | None, failed: dict | None, digest: str) -> str:
    if failed and failed.get("digest") == digest:
        return f"failed before: {failed.get('error')}"
    if manifest is None:
        return "not built yet"
    old = manifest.get("key", {})
    reasons = []
    if old.get("code") != key["code"]:
        reasons.append("code changed")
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
    """Plans and runs a :class:`~facepipe.config.Pipeline` over its build directory."""

    def __init__(self, pipeline: Pipeline, jobs: int = 1, out=sys.stderr):
        self.p = pipeline
        self.build = BuildDir(pipeline.build_dir)
        self.jobs = max(1, jobs)
        self.out = out
        self.hashes = HashCache(self.build.state / "hashes.json")
        self._code: dict[str, str] = {}
        self._plans: dict[str, list[ItemPlan]] = {}  # unforced plans, dropped when a stage runs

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
            items = list(self.done_items(value))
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

    def _outputs(self, spec: StageSpec, item: str) -> dict[str, Path]:
        """Final output paths: the templates' ``build/`` is the pipeline's build directory."""
        return {name: self.p.build_dir / template.format(item=item)[len("build/"):]
                for name, template in spec.outputs.items()}

    def _resolve_inputs(self, spec: StageSpec, item: str, upstream_done: dict[str, dict]) -> tuple[dict, dict, str | None, list[str]]:
        """(paths by input, hashes by input, blocked reason or None, left-out items)."""
        paths: dict[str, Any] = {}
        hashes: dict[str, Any] = {}
        left_out: list[str] = []
        own_collection = spec.items[1] if spec.items and spec.items[0] == "dataset" else None
        for inp in spec.inputs.values():
            if inp.kind == "file":
                p = (self.p.root / inp.ref).resolve()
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
                    p = Path(done[ALL]["outputs"][inp.field])
                    paths[inp.name], hashes[inp.name] = p, self.hashes.file(p)
                elif spec.per == "item":
                    if item not in done:
                        return paths, hashes, f"waiting for {inp.ref}/{item}", left_out
                    p = Path(done[item]["outputs"][inp.field])
                    paths[inp.name], hashes[inp.name] = p, self.hashes.file(p)
                else:
                    files = {i: Path(m["outputs"][inp.field]) for i, m in sorted(done.items())}
                    left_out += [i for i in self._all_items_of(inp.ref) if i not in done and i not in left_out]
                    if len(files) < max(spec.min_items, 1):
                        return paths, hashes, (f"only {len(files)} of {inp.ref}'s items are done "
                                               f"(min_items = {spec.min_items})"), left_out
                    paths[inp.name] = files
                    hashes[inp.name] = {k: self.hashes.file(v) for k, v in files.items()}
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
            self._code[stage] = code_hash(spec, self.hashes)
        upstream_done = {u: self.done_items(u) for u in spec.upstream}
        plans = []
        for item in self.item_list(spec):
            paths, in_hashes, blocked, left_out = self._resolve_inputs(spec, item, upstream_done)
            if blocked:
                plans.append(ItemPlan(stage, item, "blocked", blocked))
                continue
            final = self._outputs(spec, item)
            key = {"code": self._code[stage], "params": self.p.params[stage], "inputs": in_hashes,
                   "outputs": {n: str(p) for n, p in final.items()}, "item": item}
            digest = digest_of(key)
            manifest = read_record(self.build.manifest(stage, item))
            failed = read_record(self.build.failed(stage, item))
            current = manifest is not None and manifest.get("digest") == digest
            missing = [n for n, p in final.items() if not p.is_file()]
            meta = {}
            if spec.items and spec.items[0] == "dataset":
                meta = self.p.entries[spec.items[1]].items[item].meta
            job = Job(stage, spec.entry, item, spec.per, paths, final, self.p.params[stage], self.p.dataset,
                      meta, key, digest, self.build, str(self.p.root), left_out)
            if current and not missing:
                plans.append(ItemPlan(stage, item, "done", "up to date", job))
            else:
                if current:
                    reason = f"output missing: {', '.join(missing)}"
                else:
                    reason = _stale_reason(key, manifest, failed, digest)
                err = failed.get("error") if failed and failed.get("digest") == digest else None
                plans.append(ItemPlan(stage, item, "run", reason, job, err))
        return plans

    # -- running

    def clean_temporaries(self) -> int:
        """Remove temporary files left by a killed run (call only while holding the lock)."""
        n = 0
        if self.p.build_dir.exists():
            for dirpath, _dirs, files in os.walk(self.p.build_dir):
                for f in files:
                    if f.startswith(TMP_PREFIX):
                        with contextlib.suppress(FileNotFoundError):
                            os.unlink(os.path.join(dirpath, f))
                            n += 1
        return n

    def run(self, targets: list[str] | None = None, force: bool = False, dry_run: bool = False) -> int:
        """Run ``targets`` (default: the whole chain) and what they need. Returns an exit code."""
        order = self.p.closure(targets) if targets else list(self.p.stages)
        forced = set(targets or order) if force else set()
        with BuildLock(self.build.state / "lock"):
            removed = self.clean_temporaries()
            if removed:
                print(f"removed {removed} temporary file(s) left by an interrupted run", file=self.out)
            failures = 0
            try:
                for stage in order:
                    failures += self._run_stage(stage, stage in forced, dry_run)
            finally:
                self.hashes.save()
        if failures:
            print(f"{failures} item(s) failed and are quarantined; see `facepipe status` and build/logs/",
                  file=self.out)
            return EXIT_FAILED_ITEMS
        return 0

    def _run_stage(self, stage: str, force: bool, dry_run: bool) -> int:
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
        results = self._execute_all(stage, [pl.job for pl in todo])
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
        results = []
        step = max(1, len(jobs) // 10)

        def finished(r: JobResult) -> None:
            results.append(r)
            bar.update()
            if not tty and len(jobs) >= 10 and len(results) % step == 0 and len(results) < len(jobs):
                print(f"{stage}: {len(results)}/{len(jobs)}", file=self.out, flush=True)

        try:
            if self.jobs == 1 or len(jobs) == 1:
                for job in jobs:
                    job.show_progress = tty
                    finished(execute(job))
            else:
                ctx = multiprocessing.get_context("spawn")
                with cf.ProcessPoolExecutor(self.jobs, mp_context=ctx, initializer=_worker_init) as pool:
                    futures = [pool.submit(execute, job) for job in jobs]
                    try:
                        for fut in cf.as_completed(futures):
                            finished(fut.result())
                    except BaseException:
                        pool.shutdown(wait=False, cancel_futures=True)
                        raise
        finally:
            bar.close()
        return results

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
        self.hashes.save()
        return rows


# ---------------------------------------------------------------- locking


class BuildLock:
    """An exclusive ``flock`` on the build directory; the second run is told who holds it."""

    def __init__(self, path: Path):
        self.path = path
        self.fh = None

    def __enter__(self) -> "BuildLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fh = open(self.path, "a+")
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
        self.fh.seek(0)
        self.fh.truncate()
        fcntl.flock(self.fh, fcntl.LOCK_UN)
        self.fh.close()

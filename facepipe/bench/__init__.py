"""Benchmarks: each module here defines ``benchmarks(quick: bool)``, returning a list of records
or a generator yielding each record as soon as it is measured (kept if the module fails later).

A record is ``{"name", "value", "unit", "better": "lower"|"higher", "context": {...}}``.
:func:`run_all` collects them into ``results.json`` (a list of records) and a readable
``results.md`` table beside it. Speed is compared by ratios measured in one run.
"""

from __future__ import annotations

import importlib
import json
import os
import platform
import pkgutil
import time
import traceback
from pathlib import Path

from facepipe.atomic import write_text
from facepipe.errors import FacepipeError

BETTER = ("lower", "higher")


def modules() -> list[str]:
    """Names of the benchmark modules in this package."""
    return sorted(m.name for m in pkgutil.iter_modules(__path__))


def machine() -> dict:
    """Context shared by all records: host, CPU, OpenCL device."""
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    ctx = {"host": platform.node(), "cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version()}
    try:
        from facepipe.device import choose_device

        d = choose_device()
        ctx["device"] = f"{d.platform} / {d.name}"
    except Exception as exc:  # no OpenCL: the records that need it will fail on their own
        ctx["device"] = f"none ({exc})"
    return ctx


BUILD_ENV = "FACEPIPE_BENCH_BUILD"


def build_dir() -> Path:
    """The build directory the benchmark modules read: ``$FACEPIPE_BENCH_BUILD`` (set by
    ``facepipe --build-dir X bench``), else the project pipeline's build directory."""
    env = os.environ.get(BUILD_ENV)
    if env:
        return Path(env)
    from facepipe.cli import find_pipeline
    from facepipe.config import load_pipeline

    return load_pipeline(find_pipeline(None), None).build_dir


def check_record(rec: dict, module: str) -> dict:
    """Validate one record's shape; a malformed record is a bug in its module."""
    missing = {"name", "value", "unit", "better", "context"} - set(rec)
    if missing or rec["better"] not in BETTER or not isinstance(rec["value"], (int, float)):
        raise ValueError(f"benchmark module {module}: malformed record {rec!r}")
    return rec


def table(records: list[dict]) -> str:
    """A Markdown table of the records."""
    lines = ["| name | value | unit | better | context |", "|---|---:|---|---|---|"]
    for r in records:
        ctx = ", ".join(f"{k}={v}" for k, v in r["context"].items() if k not in ("host", "cpu", "python", "device"))
        lines.append(f"| {r['name']} | {r['value']:.4g} | {r['unit']} | {r['better']} | {ctx} |")
    return "\n".join(lines)


def run_all(out_dir: Path, quick: bool = False, only: list[str] | None = None) -> list[dict]:
    """Run the benchmark modules, write ``results.json`` and ``results.md``; return the records.

    The files are rewritten after every record, so a module that fails (its traceback is
    printed) loses only its records not yet measured — all of them if it returns a list,
    none of those it has yielded if it is a generator: the other modules still run, and
    the run then ends with a :class:`~facepipe.errors.FacepipeError` naming the failed modules.
    """
    shared = machine()
    records: list[dict] = []
    failed: dict[str, str] = {}
    out_dir.mkdir(parents=True, exist_ok=True)
    for name in only or modules():
        start = time.time()
        print(f"bench: {name} ...", flush=True)
        kept = len(records)
        try:
            module = importlib.import_module(f"facepipe.bench.{name}")
            for rec in module.benchmarks(quick=quick):  # a list, or a generator yielding each as it is measured
                rec = check_record(rec, name)
                rec["context"] = {**shared, **rec["context"], "module": name, "quick": quick}
                records.append(rec)
                _write_results(out_dir, shared, records, failed)
        except Exception as exc:  # one module's failure must not cost the others' results
            traceback.print_exc()
            failed[name] = f"{type(exc).__name__}: {exc} ({len(records) - kept} of its records kept)"
            print(f"bench: {name} FAILED after {time.time() - start:.1f} s", flush=True)
        else:
            print(f"bench: {name} done in {time.time() - start:.1f} s", flush=True)
        _write_results(out_dir, shared, records, failed)
    print(table(records))
    print(f"\nwrote {out_dir / 'results.json'} and {out_dir / 'results.md'}")
    if failed:
        raise FacepipeError("benchmark module(s) failed: " + "; ".join(f"{n} ({e})" for n, e in failed.items())
                            + f"; the other modules' records are in {out_dir / 'results.json'}")
    return records


def _write_results(out_dir: Path, shared: dict, records: list[dict], failed: dict[str, str]) -> None:
    write_text(out_dir / "results.json", json.dumps(records, indent=1))
    md = f"# facepipe benchmarks\n\nmachine: {shared['cpu']}, {shared['cores']} cores; device: {shared['device']}\n\n"
    if failed:
        md += "".join(f"**module {n} failed**: {e}\n\n" for n, e in failed.items())
    write_text(out_dir / "results.md", md + table(records) + "\n")

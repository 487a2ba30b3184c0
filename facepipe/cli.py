"""The ``facepipe`` command line: run, status, info, bench, and one command per stage."""

from __future__ import annotations

import argparse
import errno
import os
import sys
from pathlib import Path

from facepipe import PROJECT_ROOT
from facepipe.errors import FacepipeError, Terminated

PIPELINE_ENV = "FACEPIPE_PIPELINE"


def find_pipeline(arg: str | None) -> Path:
    """``--pipeline``, else ``$FACEPIPE_PIPELINE``, else ./pipeline.toml, else the project's."""
    for candidate in (arg, os.environ.get(PIPELINE_ENV)):
        if candidate:
            return Path(candidate)
    here = Path("pipeline.toml")
    return here if here.is_file() else PROJECT_ROOT / "pipeline.toml"


def check_outputs(inputs: list[Path | str | None], outputs: list[Path | str]) -> None:
    """For a per-file command: refuse an output that is one of the inputs, or a directory.

    Paths are compared after resolving links (and by inode when both exist), so
    ``--out ./a.ply`` against ``a.ply``, or a hard link to it, is refused too.
    """
    def same(a: Path, b: Path) -> bool:
        if a.resolve() == b.resolve():
            return True
        try:
            return os.path.samefile(a, b)
        except OSError:
            return False

    for out in map(Path, outputs):
        if out.is_dir():
            raise FacepipeError(f"{out}: is a directory; give a file name for the output")
        for inp in inputs:
            if inp is not None and same(out, Path(inp)):
                raise FacepipeError(f"{out}: output would overwrite the input {inp}; choose another output name")


def _runner(args):
    from facepipe.config import load_pipeline, parse_overrides
    from facepipe.runner import Runner

    pipeline = load_pipeline(find_pipeline(args.pipeline), args.build_dir, parse_overrides(args.set or []))
    jobs = getattr(args, "jobs", 1)
    executor, scheduler = getattr(args, "executor", None), getattr(args, "scheduler", None)
    if scheduler and executor == "processes":
        raise FacepipeError("--scheduler needs --executor dask (or leave --executor out)")
    if getattr(args, "workers", None):
        if executor != "dask" and not (executor is None and pipeline.executor == "dask"):
            raise FacepipeError("--workers N starts a local Dask cluster: use it with --executor dask "
                                "(for worker processes without Dask: -j N)")
        if scheduler:
            raise FacepipeError("--workers N starts a local cluster; with --scheduler the workers are the scheduler's")
        jobs = args.workers
    only = [i for arg in getattr(args, "items", None) or [] for i in arg.split(",") if i] or None
    return Runner(pipeline, jobs=jobs, executor=executor, scheduler=scheduler, only_items=only)


def cmd_run(args) -> int:
    runner = _runner(args)
    code = runner.run(args.stages or None, force=args.force, dry_run=args.dry_run)
    if not args.dry_run:
        report = runner.p.build_dir / "report" / "index.html"
        print(f"results under {runner.p.build_dir}/" + (f"; report: {report}" if report.is_file() else ""),
              file=sys.stderr)
    return code


def cmd_status(args) -> int:
    rows = _runner(args).status()
    cols = ("stage", "per", "done", "stale", "failed", "missing", "waiting")
    width = max(len(r["stage"]) for r in rows) if rows else 5
    print(f"{'stage':<{width}}  per   done  stale  failed  missing  waiting")
    for r in rows:
        print(f"{r['stage']:<{width}}  {r['per']:<4} " + " ".join(f"{r[c]:>6}" for c in cols[2:]))
        shown = [i for i in r["items"] if i["state"] != "done"]
        for i in shown if args.verbose else shown[:5]:
            print(f"{'':<{width}}    {i['state']:<8} {i['item']}: {i['reason']}")
        if not args.verbose and len(shown) > 5:
            print(f"{'':<{width}}    ... {len(shown) - 5} more (facepipe status -v)")
    return 0


def cmd_prune(args) -> int:
    found = _runner(args).prune(dry_run=args.dry_run)
    verb = "would remove" if args.dry_run else "removed"
    for stage, item, files in found:
        print(f"{stage}/{item}: {verb} {len(files)} file(s)" + "".join(f"\n    {f}" for f in files if args.verbose))
    n = sum(len(files) for _s, _i, files in found)
    print(f"{len(found)} item(s) no longer in the pipeline; {verb} {n} file(s)")
    return 0


def cmd_info(args) -> int:
    from facepipe.device import ENV_VAR, choose_device, list_devices

    devices = list_devices()
    chosen = choose_device(args.device)
    for d in devices:
        mark = "*" if d == chosen else " "
        print(f"{mark} {d.spec}  {d.platform} ({d.platform_version})")
        print(f"        {d.name}: {d.kind}, {d.version}, {d.global_mem_mib} MiB, {d.compute_units} compute units")
    print(f"\nthe pipeline uses device {chosen.spec} (*): {chosen.name}")
    print(f"choose another with {ENV_VAR}=P:D (platform:device index) or {ENV_VAR}=<name substring>, "
          "or `--device` on any command")
    return 0


def cmd_bench(args) -> int:
    from facepipe.bench import run_all

    from facepipe.bench import BUILD_ENV
    from facepipe.config import load_pipeline

    build = load_pipeline(find_pipeline(args.pipeline), args.build_dir).build_dir
    if args.build_dir is not None or BUILD_ENV not in os.environ:
        os.environ[BUILD_ENV] = str(build)  # the modules measure this build (`--build-dir` included)
    if args.out is None:  # under the pipeline's build directory, wherever this runs from (as `run` writes)
        out = build / "bench"
    else:
        out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise FacepipeError(f"{out}: is not a directory; --out names the folder for results.json and results.md")
    run_all(out, quick=args.quick, only=args.only)
    return 0


def cmd_import_scan(args) -> int:
    """One file: a real scan + landmarks -> ``--out X.ply`` (mm, per-vertex colour), ``X.pp``, ``X.json``."""
    from facepipe.atomic import atomic_paths
    from facepipe.io import side_paths, write_json, write_landmarks, write_mesh
    from facepipe.real import import_scan

    side = side_paths(args.out)
    check_outputs([args.mesh, args.landmarks], [args.out, side.landmarks, side.json])
    scan = import_scan(args.mesh, args.landmarks, args.names, args.units)   # every check before any write
    mesh, landmarks = scan.mesh, scan.landmarks
    with atomic_paths(args.out, side.landmarks, side.json) as (mesh_tmp, lm_tmp, json_tmp):   # all or nothing
        write_mesh(mesh_tmp, mesh)
        write_landmarks(lm_tmp, landmarks, mesh_name=Path(args.out).name)
        write_json(json_tmp, {"command": "import-scan", "mesh": str(args.mesh), "landmarks": str(args.landmarks),
                              "units": args.units, "scale_to_mm": scan.scale, "vertices": len(mesh.vertices),
                              "triangles": len(mesh.faces), "landmark_names": sorted(landmarks, key=int),
                              "coloured": mesh.colors is not None, "warnings": scan.warnings})
    for w in scan.warnings:
        print(f"warning: {w}", file=sys.stderr)
    print(f"wrote {args.out}, {side.landmarks}, {side.json}")
    return 0


def cmd_cleanup(args) -> int:
    """One file: a raw scan + landmarks -> ``--out CLEAN.ply`` (mm, the scan's frame), ``CLEAN.pp``, ``CLEAN.json``."""
    from facepipe.atomic import atomic_paths
    from facepipe.cleanup import CleanupParams, clean_scan
    from facepipe.io import read_landmarks, read_mesh, side_paths, write_json, write_landmarks, write_mesh

    side = side_paths(args.out)
    check_outputs([args.raw, args.landmarks], [args.out, side.landmarks, side.json])
    result = clean_scan(read_mesh(args.raw), read_landmarks(args.landmarks), CleanupParams(units=args.units),
                        path=args.raw)
    with atomic_paths(args.out, side.landmarks, side.json) as (mesh_tmp, lm_tmp, json_tmp):   # all or nothing
        write_mesh(mesh_tmp, result.mesh)
        write_landmarks(lm_tmp, result.landmarks, mesh_name=Path(args.out).name)
        write_json(json_tmp, {"command": "cleanup", "source": str(args.raw), **result.report})
    for w in result.report["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    print(f"wrote {args.out}, {side.landmarks}, {side.json}")
    return 0


def cmd_register(args) -> int:
    """One file: a cleaned scan + landmarks -> ``--out REG.ply`` (prototype topology, scan frame, mm), ``REG.pp``, ``REG.json``."""
    from facepipe.atomic import atomic_paths
    from facepipe.io import side_paths, write_json, write_landmarks, write_mesh
    from facepipe.register import load_prototype, params_from_dict, register_scan

    side = side_paths(args.out)
    proto_dir = PROJECT_ROOT / "data" / "prototype"
    proto_mesh = args.prototype or proto_dir / "prototype.ply"
    proto_lm = args.prototype_landmarks or (proto_dir / "prototype.pp" if args.prototype is None else None)
    if proto_lm is None:
        raise FacepipeError("--prototype needs --prototype-landmarks (its landmarks, .pp/.ljson/.csv)")
    npz = proto_dir / "prototype.npz" if args.prototype is None else None
    check_outputs([args.scan, args.landmarks, proto_mesh, proto_lm], [args.out, side.landmarks, side.json])
    params = params_from_dict({"method": args.method})
    proto = load_prototype(proto_mesh, proto_lm, npz, max_loop_mm=params.max_loop_mm)
    mesh, landmarks, record, reg = register_scan(args.scan, args.landmarks, proto, params)
    with atomic_paths(args.out, side.landmarks, side.json) as (mesh_tmp, lm_tmp, json_tmp):   # all or nothing
        write_mesh(mesh_tmp, mesh)
        write_landmarks(lm_tmp, landmarks, mesh_name=Path(args.out).name)
        write_json(json_tmp, {"command": "register", "source": str(args.scan), "prototype": str(proto_mesh), **record})
    for note in reg.notes:
        print(f"note: {note}", file=sys.stderr)
    print(f"wrote {args.out}, {side.landmarks}, {side.json}")
    return 0


def cmd_stage(args) -> int:
    runner = _runner(args)
    return runner.run([args.stage_name], force=args.force, dry_run=args.dry_run)


def build_parser(stage_names: list[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="facepipe", description=__doc__)
    parser.add_argument("--pipeline", help="pipeline file (default: ./pipeline.toml, else the project's)")
    parser.add_argument("--build-dir", help="build directory (default: the pipeline's, build/)")
    parser.add_argument("--set", action="append", metavar="STAGE.PARAM=VALUE",
                        help="override a stage parameter (repeatable)")
    parser.add_argument("--device", help="OpenCL device: P:D index or name substring (sets FACEPIPE_DEVICE)")
    sub = parser.add_subparsers(dest="command", required=True)

    def runlike(p):
        p.add_argument("-j", "--jobs", type=int, default=1, help="parallel jobs (processes)")
        p.add_argument("--executor", choices=["processes", "dask"],
                       help="where items run (default: [pipeline] executor, else processes)")
        p.add_argument("--scheduler", metavar="tcp://HOST:8786", help="run the items on this Dask scheduler's workers")
        p.add_argument("--workers", type=int, metavar="N", help="--executor dask: start a local cluster of N worker processes")
        p.add_argument("--force", action="store_true", help="rerun the named stages even when up to date")
        p.add_argument("--items", action="append", metavar="ID[,ID...]",
                       help="only these items (scans, images) of the per-item stages; per = \"all\" stages are "
                            "not run (with --force: rerun just these items)")
        p.add_argument("--dry-run", action="store_true", help="only say what would run, and why")

    p = sub.add_parser("run", help="run what is stale, in dependency order")
    p.add_argument("stages", nargs="*", help="stages to bring up to date (default: the whole chain)")
    runlike(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("status", help="per stage: done / stale / failed / missing items, with reasons")
    p.add_argument("-v", "--verbose", action="store_true", help="list every item that is not done")
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("prune", help="remove the outputs, manifests, logs and failure records of items the "
                                     "pipeline no longer has (a scan removed from its dataset, a removed stage)")
    p.add_argument("--dry-run", action="store_true", help="only list what would be removed")
    p.add_argument("-v", "--verbose", action="store_true", help="list every file")
    p.set_defaults(func=cmd_prune)

    p = sub.add_parser("info", help="OpenCL platforms and devices, and which one the pipeline uses")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("bench", help="run the benchmarks; write build/bench/results.json and a table")
    p.add_argument("--quick", action="store_true", help="smaller sizes and fewer repeats")
    p.add_argument("--only", nargs="*", help="benchmark modules to run (default: all)")
    p.add_argument("--out", help="output folder (default: the pipeline's build directory's bench/)")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("import-scan", help="one real scan (OBJ/PLY + landmarks) to PLY in mm with .pp and .json")
    p.add_argument("mesh", type=Path)
    p.add_argument("--landmarks", type=Path, required=True, help=".pp, .ljson or .csv")
    p.add_argument("--names", nargs="*", help="iBUG indices of the points of an unnamed (CSV) landmark file")
    p.add_argument("--units", default="auto", choices=["auto", "m", "cm", "mm"])
    p.add_argument("--out", type=Path, required=True, help="X.ply; X.pp and X.json are written beside it")
    p.set_defaults(func=cmd_import_scan)

    p = sub.add_parser("cleanup", help="one raw scan + landmarks to a clean face surface (mm) with .pp and .json")
    p.add_argument("raw", type=Path, help="raw scan (PLY/OBJ)")
    p.add_argument("--landmarks", type=Path, required=True, help=".pp, .ljson or .csv (names = iBUG-68 indices)")
    p.add_argument("--units", default="auto", choices=["auto", "m", "cm", "mm"])
    p.add_argument("--out", type=Path, required=True, help="CLEAN.ply; CLEAN.pp and CLEAN.json are written beside it")
    p.set_defaults(func=cmd_cleanup)

    p = sub.add_parser("register", help="one cleaned scan + landmarks onto the prototype: REG.ply (prototype topology), .pp, .json")
    p.add_argument("scan", type=Path, help="cleaned scan (PLY/OBJ, mm)")
    p.add_argument("--landmarks", type=Path, required=True, help=".pp, .ljson or .csv (names = iBUG-68 indices)")
    p.add_argument("--prototype", type=Path, help="prototype mesh (default: data/prototype/prototype.ply)")
    p.add_argument("--prototype-landmarks", type=Path, help="the prototype's landmarks (vertices of it)")
    p.add_argument("--method", default="dense", help="dense (default: TPS + closest point + ARAP refinement, no geodesics), geodesic (the same from the gated geodesic embeddings), paper, euclidean, rigid_icp, embedding:K")
    p.add_argument("--out", type=Path, required=True, help="REG.ply; REG.pp and REG.json are written beside it")
    p.set_defaults(func=cmd_register)

    from facepipe.stages.fit import add_cli as add_fit_cli   # facepipe fit IMAGE ... --out DIR (engineer F)
    add_fit_cli(sub)

    for name in stage_names:
        if name.replace("_", "-") in sub.choices:   # a per-file command of that name (cleanup): use `run NAME`
            continue
        p = sub.add_parser(name.replace("_", "-"), help=f"run stage {name} (and what it needs)")
        runlike(p)
        p.set_defaults(func=cmd_stage, stage_name=name)
    return parser


def _stage_names() -> list[str]:
    """Stage names for per-stage subcommands, read from the stage files (no validation here)."""
    stages_dir = find_pipeline(None).parent / "stages"
    return sorted(p.stem for p in stages_dir.glob("*.toml"))


def main(argv: list[str] | None = None) -> int:
    from facepipe.workers import single_thread_blas

    single_thread_blas()  # before anything loads NumPy: one BLAS thread per process (see facepipe.workers)
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(_stage_names()).parse_args(argv)
    if args.device:
        from facepipe.device import ENV_VAR

        os.environ[ENV_VAR] = args.device
    try:
        code = args.func(args)
        sys.stdout.flush()
        return code
    except BrokenPipeError:
        return _stdout_closed()
    except FacepipeError as exc:
        print(f"facepipe: error: {exc}", file=sys.stderr)
        return 2
    except Terminated:
        print("facepipe: terminated (SIGTERM); completed items are kept, rerun to continue", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print("facepipe: interrupted; completed items are kept, rerun to continue", file=sys.stderr)
        return 130
    except OSError as exc:  # a file the command was told to read or write: one line, no traceback
        if exc.errno == errno.EPIPE:
            return _stdout_closed()
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"facepipe: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2


def _stdout_closed() -> int:
    """The reader of stdout went away (``facepipe status | head -1``): stop quietly, status 141 like SIGPIPE."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # the interpreter's final flush must not fail again
    except (OSError, ValueError):
        pass
    return 141


if __name__ == "__main__":
    sys.exit(main())

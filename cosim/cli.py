"""Command line: ``python -m cosim build | check | run`` (also installed as ``tendon-cosim``).

- ``build [--out DIR]``: build every registered FMU (default ``build/fmus``); exit code = number
  of validation problems (a registered FMU whose script does not exist yet is skipped).
- ``check [--dir DIR]``: validate every ``*.fmu`` in DIR with fmpy; print each problem; exit
  code = number of problems (capped at 255), 0 = all valid.
- ``run SYSTEM.toml [--out DIR] [--stop-time S] [--set COMPONENT.PARAMETER=VALUE ...] [--quiet]``:
  run a system; writes ``run.csv`` and ``run.json`` to DIR (default ``runs/<system>-<time>``).
  Exit 0 completed, 1 the run failed, 2 a configuration error.

Exit-time crash: pythonfmu's native wrapper has a use-after-free in its unload handlers, so a
process that loaded several pythonfmu FMUs can abort at interpreter exit ("corrupted
double-linked list", exit 134) after all its work is done. :func:`entry_point` therefore
finishes with logging shutdown, flushing stdout/stderr and ``os._exit(code)``: the exit code is
the command's own and the library's unload handlers never run. Every file a command writes is
closed before that (the master's ExitStack and the run log close theirs). ``main()`` itself
returns normally, so it can be called from tests.
"""

from __future__ import annotations

import argparse
import datetime
import logging
import os
import sys
from pathlib import Path
from typing import Sequence

from cosim.errors import BuildError, BundleConflictError, ConfigError, RunFailed

log = logging.getLogger(__name__)
_MAX_EXIT = 255  # exit statuses wrap modulo 256: 256 problems must not read as success


def _parser() -> argparse.ArgumentParser:
    from cosim.fmu_build import DEFAULT_FMU_DIR

    ap = argparse.ArgumentParser(prog="python -m cosim", description="Micro-IGES MPC co-simulation")
    ap.add_argument("-v", "--verbose", action="store_true", help="debug logging (FMU messages too)")
    sub = ap.add_subparsers(dest="command", required=True)
    b = sub.add_parser("build", help="build every registered FMU")
    b.add_argument("--out", type=Path, default=DEFAULT_FMU_DIR, help=f"output folder ({DEFAULT_FMU_DIR})")
    c = sub.add_parser("check", help="validate every FMU in a folder (exit code = problems)")
    c.add_argument("--dir", type=Path, default=DEFAULT_FMU_DIR, help=f"FMU folder ({DEFAULT_FMU_DIR})")
    r = sub.add_parser("run", help="run a system TOML file")
    r.add_argument("system", type=Path, help="the system TOML file")
    r.add_argument("--out", type=Path, default=None, help="output folder (default runs/<system>-<time>)")
    r.add_argument("--stop-time", type=float, default=None, dest="stop_time_s", help="override stop_time_s")
    r.add_argument("--set", action="append", default=[], dest="overrides", metavar="COMP.PARAM=VALUE",
                   help="override an FMU parameter (VALUE is a TOML scalar); repeatable")
    r.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR, help="where FMUs are looked up")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress bar, no summary line")
    return ap


def _build(args: argparse.Namespace) -> int:
    from cosim.fmu_build import build_all

    total = 0
    for o in build_all(args.out):
        if o.skipped:
            print(f"skipped {o.name}: {o.skipped}")
            continue
        print(f"built {o.path} ({len(o.problems)} problems)")
        for p in o.problems:
            print(f"  {p}")
        total += len(o.problems)
    return min(total, _MAX_EXIT)


def _check(args: argparse.Namespace) -> int:
    from cosim.fmu_build import check_dir

    results = check_dir(args.dir)
    if not results:
        print(f"no FMUs in {args.dir}")
        return 1
    total = 0
    for path, problems in results.items():
        print(f"{path.name}: {len(problems)} problems")
        for p in problems:
            print(f"  {p}")
        total += len(problems)
    return min(total, _MAX_EXIT)


def _run(args: argparse.Namespace) -> int:
    from cosim.master import run_system
    from cosim.system import load_system

    system = load_system(args.system, overrides=args.overrides, stop_time_s=args.stop_time_s,
                         fmu_dir=args.fmu_dir)
    out = args.out
    if out is None:
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        out = Path("runs") / f"{Path(args.system).stem}-{stamp}"
    result = run_system(system, out, progress=not args.quiet)
    if not args.quiet:
        print(f"{result.status}: {result.steps} steps in {result.wall_time_s:.2f} s -> {result.csv_path}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv``, run the command, return its exit code (never calls sys.exit itself)."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        return {"build": _build, "check": _check, "run": _run}[args.command](args)
    except ConfigError as exc:
        print(f"configuration error: {exc}", file=sys.stderr)
        return 2
    except BundleConflictError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except RunFailed as exc:
        print(f"run failed: {exc}\n  rows kept in {exc.result.csv_path}, status in "
              f"{exc.result.run_json_path}", file=sys.stderr)
        return 1
    except BuildError as exc:
        print(f"build error: {exc}", file=sys.stderr)
        return 1


def entry_point(argv: Sequence[str] | None = None) -> None:
    """Run :func:`main` and leave with ``os._exit`` (see the module docstring for why)."""
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse: --help, usage errors
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)

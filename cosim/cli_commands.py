"""The handlers of the command line's subcommands (:mod:`cosim.cli` parses, then calls one).

Each handler takes the parsed arguments, delegates to the library and prints what it did; it
returns the exit code (see :mod:`cosim.cli` for each command's codes) and lets the library's
errors through, which :func:`cosim.cli.main` turns into exit codes. :data:`COMMANDS` maps every
subcommand to its handler. Here: building and checking FMUs, runs, the paper's results, the bench,
sweeps and the SSP export; the HIL subcommands' handlers are in :mod:`cosim.cli_hil_commands`.
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path
from typing import Callable, Mapping

from cosim.cli_hil_commands import HIL_COMMANDS
from cosim.cli_platform_commands import PLATFORM_COMMANDS
from cosim.core.errors import ConfigError, RunFailed
from cosim.core.paths import DEFAULT_FMU_DIR

_MAX_EXIT = 255  # exit statuses wrap modulo 256: 256 problems must not read as success


def _sweep(args: argparse.Namespace) -> int:
    from cosim.tools.sweep import load_sweep, run_sweep

    cfg = load_sweep(args.sweep, fmu_dir=args.fmu_dir)
    out = args.out if args.out is not None else Path("runs") / "sweeps" / cfg.name

    def done(r) -> None:
        params = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in r.parameters.items())
        print(f"{r.key} {r.system.stem} [{params}]: {'cached' if r.cached else r.status} "
              f"({r.wall_time_s:.0f} s)", flush=True)

    def progress(doc) -> None:
        best = doc["best"]
        best_text = "none feasible yet" if best is None else \
            f"trial {best['trial']}: error ratio {best['error_ratio']:.3g}, time ratio {best['time_ratio']:.3g}"
        print(f"tuning: {doc['completed']} completed, {doc['running']} running, {doc['failed']} failed of "
              f"{doc['trials']} trials ({doc['elapsed_s']:.0f} s); best so far {best_text}", flush=True)

    result = run_sweep(cfg, out, scheduler=args.scheduler, workers=args.workers, fmu_dir=args.fmu_dir,
                       progress=True, on_done=done, on_progress=progress)
    print(f"wrote {result.csv_path}, {result.png_path} ({len(result.results)} runs, {result.n_failed} failed)")
    if result.tuning is not None:
        t = result.tuning
        print(t.md_path.read_text())
        print(f"wrote {t.md_path}, {t.json_path}, {t.csv_path}, {t.png_path}")
        return 0 if t.chosen is not None else 1
    return 0 if result.n_failed == 0 else 1


def _held_out(args: argparse.Namespace) -> int:
    from cosim.tools.sweep.held_out import parse_number, parse_weights, run_held_out
    from cosim.tools.sweep.held_out_report import write_held_out

    weights = [parse_weights(w) for w in args.weights]
    paths, seed = parse_number(args.paths, "--paths", whole=True), parse_number(args.seed, "--seed", whole=True)
    workers = parse_number(args.workers, "--workers", whole=True, low=1)
    stop = None if args.stop_time_s is None else parse_number(args.stop_time_s, "--stop-time", low=1e-9,
                                                                   what="a positive number of seconds")

    def done(r) -> None:
        print(f"{r.key} {r.system.stem}: {'cached' if r.cached else r.status.splitlines()[0][:120]} "
              f"({r.wall_time_s:.0f} s)", flush=True)

    run = run_held_out(weights, paths=int(paths), seed=int(seed), out_dir=args.out, fmu_dir=args.fmu_dir,
                       stop_time_s=stop, scenarios=args.scenarios, scheduler=args.scheduler, workers=int(workers),
                       on_done=done)
    files = write_held_out(run)
    print(files["md"].read_text())
    print("wrote " + ", ".join(str(f) for f in files.values()))
    verdict = json.loads(files["json"].read_text())["verdict"]
    return 0 if all(v["meets_target"] is not False for v in verdict.values()) else 1


def _export_ssp(args: argparse.Namespace) -> int:
    from cosim.tools.ssp_export import export_ssp

    e = export_ssp(args.out, test=args.test, fmu_dir=args.fmu_dir)
    print(f"wrote {e.path}: {', '.join(e.ssds)}; {', '.join(e.resources)}; {e.connections} connections, "
          f"{e.parameters} parameters")
    return 0


def _build(args: argparse.Namespace) -> int:
    """The Python FMUs and the native controller beside them: TendonMpcNative.fmu (FMI 2.0) and
    TendonMpcNative3.fmu (FMI 3.0), or the versions of ``--fmi``; ``--native``: only the native ones.
    Without a C compiler the native FMUs are skipped with one line (exit 0); with ``--native`` that
    is a build error."""
    from cosim.packaging.native_fmu import NAME, NAME3, NoCompilerError, build_native_fmu

    total = 0
    if not getattr(args, "native", False):
        total = _build_python(args)
    versions = sorted(set(getattr(args, "fmi_versions", None) or (2, 3)))
    try:
        outcomes = [build_native_fmu(args.out, fmi_version=v) for v in versions]
    except NoCompilerError as exc:
        if getattr(args, "native", False):
            raise
        print(f"skipped {' and '.join(f'{NAME if v == 2 else NAME3}.fmu' for v in versions)}: {exc}")
        outcomes = []
    for o in outcomes:
        print(f"built {o.path} ({len(o.problems)} problems)")
        for p in o.problems:
            print(f"  {p}")
        total += len(o.problems)
    return min(total, _MAX_EXIT)


def _build_python(args: argparse.Namespace) -> int:
    from cosim.packaging.fmu_build import build_all

    total = 0
    for o in build_all(args.out):
        print(f"built {o.path} ({len(o.problems)} problems)")
        for p in o.problems:
            print(f"  {p}")
        total += len(o.problems)
    from fmu_controller.compiled_function import default_cache_dir
    from fmu_controller.mpc_build import BUNDLED_HORIZONS

    print(f"controller core: horizons N = {', '.join(map(str, BUNDLED_HORIZONS))} compiled in (TendonMpc.fmu); "
          f"others compile on first use into the cache {default_cache_dir()}")
    return total


def _variables(args: argparse.Namespace) -> int:
    from cosim.packaging.variable_docs import variables_markdown, write_variables_markdown

    if args.out is None:
        print(variables_markdown(), end="")
    else:
        print(f"wrote {write_variables_markdown(args.out)}")
    return 0


def _check(args: argparse.Namespace) -> int:
    from cosim.packaging.fmu_build import check_dir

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
    if args.host == "c":
        total += _check_c_host(args)
    return min(total, _MAX_EXIT)


def _check_c_host(args: argparse.Namespace) -> int:
    """The C-host cases (:mod:`cosim.tools.host_check`), one line each as it ends; returns the failures."""
    from cosim.tools.host_check import TOLERANCE, check_c_host

    if args.repeat < 1:
        raise ConfigError(f"--repeat: expected at least 1, got {args.repeat}")

    def show(r) -> None:
        verdict = "ok" if r.passed else "FAILED"
        print(f"c host {r.name}: {verdict}: exit {r.returncode} ({r.clean_exits}/{r.runs} runs exit 0), "
              f"{r.rows} rows, largest difference {r.max_diff:.3g} (<= {TOLERANCE:g} required)", flush=True)
        for p in r.problems[:10]:
            print(f"  {p}", flush=True)

    results = check_c_host(args.dir, args.work, names=args.cases, repeat=args.repeat, progress=show)
    failed = sum(not r.passed for r in results)
    print(f"c host: {len(results) - failed} of {len(results)} cases passed")
    return failed


def _run(args: argparse.Namespace) -> int:
    from cosim.core.fmu_choice import parse_fmu_choices
    from cosim.core.link_report import summary_line
    from cosim.core.master import run_system
    from cosim.core.supervision import StallInjection
    from cosim.core.system import load_system

    stall = StallInjection.parse(args.inject_stall) if args.inject_stall is not None else None
    system = load_system(args.system, overrides=args.overrides, stop_time_s=args.stop_time_s,
                         coupling=args.coupling, fmu_dir=args.fmu_dir, fmus=parse_fmu_choices(args.fmus))
    if stall is not None:
        stall.period_steps(system.experiment.step_s)  # a bad period is a configuration error, before the run
    out = args.out
    if out is None:
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        out = Path("runs") / f"{Path(args.system).stem}-{stamp}"
    try:
        result = run_system(system, out, progress=not args.quiet, inject_stall=stall,
                            realtime_priority=args.rt_priority)
    except RunFailed as exc:
        if system.report is not None:
            _report(system, exc.result.out_dir, exc.result.status, quiet=args.quiet)
        raise
    if not args.quiet:
        pacing = result.pacing
        paced = (f"; real time: {pacing.overruns} overruns, lateness p99 {pacing.lateness_ms_p99} ms, "
                 f"max {pacing.max_lateness_ms:g} ms late, priority {pacing.priority['obtained']}"
                 if pacing is not None and pacing.priority is not None else "")
        link = summary_line(result.link)
        print(f"{result.status}: {result.steps} steps in {result.wall_time_s:.2f} s -> {result.csv_path}"
              f" ({result.stop_reason}{paced})" + (f"; {link}" if link else ""))
    if system.report is not None:
        return _report(system, result.out_dir, result.status, quiet=args.quiet)
    return 0


def _report(system, out_dir: Path, run_status: str, *, quiet: bool) -> int:
    """Write the system's ``[report]`` beside its trajectory; 0, or 1 if it could not be written."""
    from cosim.paper.tracking_report import ReportError, report_for_run

    try:
        report = report_for_run(system, out_dir, run_status)
    except ReportError as exc:
        print(f"report error: {exc}", file=sys.stderr)
        return 1
    if not quiet:
        print(report.line)
    return 0


def _table2(args: argparse.Namespace) -> int:
    from cosim.paper.table2 import parse_tests, run_table2, table2_console
    from cosim.paper.table2_compare import comparison_markdown, weights_command

    from cosim.paper.scenarios import CONTROLLER_FMUS

    tests = parse_tests(args.tests) if args.tests is not None else None
    command = weights_command(args.weights, args.controller)

    def run(out: Path, command):
        return run_table2(out, tests=tests, jobs=args.jobs, fmu_dir=args.fmu_dir, timeout_s=args.timeout_s,
                          progress=True, command=command, controller_fmu=CONTROLLER_FMUS[args.controller],
                          on_done=lambda o: print(f"test {o.test}: {o.error or 'done'} in {o.wall_time_s:.0f} s",
                                                  flush=True))

    result = run(args.out, command)
    print(table2_console(result.rows, details=str(result.md_path)))
    print(result.files_line())
    if args.weights == "paper":
        return 0 if result.all_completed else 1
    baseline = run(args.out / "paper_weights", weights_command("paper", args.controller))
    text = comparison_markdown(args.weights, result.rows, baseline.rows)
    (args.out / "table2_compare.md").write_text(text)
    print(text)
    print(f"wrote {args.out / 'table2_compare.md'}")
    return 0 if result.all_completed and baseline.all_completed else 1


def _demo(args: argparse.Namespace) -> int:
    from cosim.paper.demo import run_demo

    return run_demo(args.out, fmu_dir=args.fmu_dir, jobs=args.jobs, say=lambda text: print(text, flush=True)).exit_code


def _collect(args: argparse.Namespace) -> int:
    from cosim.paper.collect import collect

    result = collect(args.out, plant_fmu=args.plant_fmu, seed=args.seed, plot_path=args.plot, progress=True)
    print(f"kept {result.n_samples} of {result.n_steps} steps in {result.wall_time_s:.1f} s -> {result.data_path}")
    return 0


def _train(args: argparse.Namespace) -> int:
    from cosim.paper.torque_report import train_and_report

    report, _ = train_and_report(args.data, args.out, args.results, seed=args.seed)
    print(f"trained in {report.wall_time_s:.1f} s ({report.epochs} epochs) -> {report.model_path}")
    for split, values in report.rmse_mnm.items():
        print(f"  RMSE {split:<10} [mN.m]: " + " ".join(f"{v:.3f}" for v in values))
    print(f"Table I: {args.results / 'table1.md'}")
    return 0


def _bench(args: argparse.Namespace) -> int:
    from cosim.tools.bench import run_bench
    from cosim.tools.bench_horizons import parse_horizons

    try:
        horizons = () if args.horizons is None else parse_horizons(args.horizons, name="--horizons")
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    run_bench(args.out, steps=args.steps, fmu_dir=None if args.quick else args.fmu_dir,
              train_data=None if args.quick else args.data, horizons=horizons,
              native_fmu_dir=None if args.no_native else args.fmu_dir, echo=print)
    return 0


def add_cross_check(sub: argparse._SubParsersAction) -> None:
    """``cross-check``'s arguments (here beside its handler: cli.py is full)."""
    cc = sub.add_parser("cross-check", help="write the FMI compatibility-information files of our FMUs")
    cc.add_argument("--out", type=Path, required=True, help="the folder (its fmus/ tree is written)")
    cc.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR, help="where the FMUs are taken from")
    cc.add_argument("--stop-time", type=float, default=0.2, dest="stop_time_s", help="each reference's length (0.2 s)")


def _cross_check(args: argparse.Namespace) -> int:
    """The compatibility files (cosim.tools.cross_check): one line per FMU written and per FMU left out."""
    from cosim.tools.cross_check import write_cross_check

    result = write_cross_check(args.out, fmu_dir=args.fmu_dir, stop_time_s=args.stop_time_s)
    for folder in result.folders.values():
        print(f"wrote {folder}")
    for name, why in result.left_out.items():
        print(f"left out {name}: {why}")
    return 0


#: Every subcommand's handler, by the subcommand's name.
COMMANDS: Mapping[str, Callable[[argparse.Namespace], int]] = {
    "build": _build, "variables": _variables, "check": _check, "run": _run, "table2": _table2, "demo": _demo,
    "collect": _collect, "train": _train, "bench": _bench, "sweep": _sweep, "held-out": _held_out,
    "export-ssp": _export_ssp, "cross-check": _cross_check, **HIL_COMMANDS, **PLATFORM_COMMANDS}

"""Command line: ``python -m cosim build | check | run | table2 | demo | collect | train | bench | emulate |
hil-key | sweep | export-ssp | hil-soak``
(also installed as ``tendon-cosim``).

- ``build [--out DIR]``: build every registered FMU (default ``build/fmus``); exit code = number
  of validation problems (a build error, a missing script included, is exit 1).
- ``check [--dir DIR] [--host c [--case NAME ...] [--repeat N] [--work DIR]]``: validate every
  ``*.fmu`` in DIR with fmpy; print each problem. ``--host c`` also runs the FMUs through our C
  importer (:mod:`cosim.tools.host_check`: plant, controller, three closed loops, HIL against the
  emulator), each compared with the fmpy master to 1e-9 and required to exit 0 (``--repeat N``
  host runs each). Exit code = validation problems + failed cases (capped at 255), 0 = all good.
- ``run SYSTEM.toml [--out DIR] [--stop-time S] [--coupling C] [--set COMPONENT.PARAMETER=VALUE ...] [--quiet]``:
  run a system; writes ``trajectory.csv`` and ``run.json`` to DIR (default
  ``runs/<system>-<time>``) and, if the system has a ``[report]`` table, the report beside them
  (``kind = "tracking"``: summary.json and plots, :mod:`cosim.paper.tracking_report`), also after a
  failed run (marked incomplete). ``--inject-stall DURATION_S,PERIOD_S``: the master's loop
  sleeps DURATION_S before the step at every multiple of PERIOD_S of simulated time (a stalled
  master, for soaks; counted in run.json ``injected_stalls``). ``--no-rt-priority``: a real-time run
  keeps the normal scheduling priority (by default it tries SCHED_FIFO 10, SCHED_RR, nice -5, and
  run.json ``realtime.priority`` says what it got). Exit 0 completed, 1 the run or its
  report failed, 2 a configuration error, 3 a supervised stop (a component's ``fault`` output
  stopped the run; the reason is printed: ``run failed: supervised stop: <reason>``).
- ``table2 [--out results] [--tests 1,2,...] [--jobs 2]``: the paper's Table II tests, each in
  its own process (:mod:`cosim.paper.table2`); exit 0 when every test completed, else 1.
- ``demo [--out results]``: build, check, run Table II and print the table (:mod:`cosim.paper.demo`);
  exit 1 when the controller or the plant FMU cannot be built.
- ``collect [--out data/excitation.npz]``: the excitation protocol on the plant FMU, saved as
  the torque model's data set (:func:`cosim.paper.collect.collect`).
- ``train [--data data/excitation.npz] [--out models/torque_ann.npz]``: fit the torque networks
  (:func:`fmu_controller.torque_training.train`; needs torch) and print the RMSE per motor.
- ``emulate [--port P] [--host H] [--fmu F] [--key-file F] [--loss F] [--burst-loss F --burst-len MIN,MAX]
  [--delay-ms D] [--jitter-ms J] [--reorder F] [--duplicate F] [--seed S] [--stall-motor M --stall-at S]
  [--tap-port P] [--summary-json F]``: the plant FMU behind the HIL protocol v2, ticking on the wall
  clock at 10 ms, with injected faults (:mod:`cosim.hil.emulator`); prints ``emulator listening on
  HOST:PORT``, serves until SIGINT or SIGTERM, prints its counters (and writes them to the summary
  JSON every second and at exit); exit 0, 1 if it cannot start, 2 for a bad option or key file.
- ``hil-key F``: write a fresh 32-byte HIL key (64 hex digits) to the new file F, mode 0600; exit
  0, 2 if F exists or cannot be created.

- ``sweep SWEEP.toml [--out DIR] [--scheduler tcp://HOST:PORT] [--workers N]``: a parameter
  sweep or weight tuning, one co-simulation process per task on Dask (:mod:`cosim.tools.sweep`);
  results.csv/.png (and tuning.md/.json) in DIR (default ``runs/sweeps/<name>``), resumable;
  exit 0 when every run completed (tuning: a feasible best was found), else 1.
- ``export-ssp [--test N] [--out build/TendonMpc.ssp] [--fmu-dir DIR]``: the scenario as an SSP
  archive with its HIL variant (:mod:`cosim.tools.ssp_export`).
- ``hil-soak [--out results/hil_soak] [--quick] [--scenarios a,b,...] [--fmu-dir DIR] [--timeout S]
  [--set COMP.PARAM=VALUE ...] [--emulator-cmd CMD]``: test 2 through the emulator under each fault scenario, every run in a
  child (:mod:`cosim.tools.hil_soak`); one line per scenario start and end on stderr; soak.json/.md/.png
  in --out; prints the verdict table; exit 0 when every target holds, 1 when one does not, 2 a
  bad option.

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

from cosim.core.errors import BuildError, BundleConflictError, ConfigError, HostError, RunFailed

log = logging.getLogger(__name__)
_MAX_EXIT = 255  # exit statuses wrap modulo 256: 256 problems must not read as success
#: ``run`` (and ``hil-soak``'s children): a component's supervisor stopped the run.
EXIT_SUPERVISED_STOP = 3


def _parser() -> argparse.ArgumentParser:
    from cosim.core.paths import DEFAULT_FMU_DIR
    from cosim.core.system_records import COUPLINGS

    ap = argparse.ArgumentParser(prog="python -m cosim", description="Micro-IGES MPC co-simulation")
    ap.add_argument("-v", "--verbose", action="store_true", help="debug logging (FMU messages too)")
    sub = ap.add_subparsers(dest="command", required=True)
    b = sub.add_parser("build", help="build every registered FMU")
    b.add_argument("--out", type=Path, default=DEFAULT_FMU_DIR, help=f"output folder ({DEFAULT_FMU_DIR})")
    c = sub.add_parser("check", help="validate every FMU in a folder (exit code = problems)")
    c.add_argument("--dir", type=Path, default=DEFAULT_FMU_DIR, help=f"FMU folder ({DEFAULT_FMU_DIR})")
    c.add_argument("--host", choices=("c",), default=None,
                   help="also run every FMU through our C importer and compare with the fmpy master")
    c.add_argument("--case", action="append", default=[], dest="cases",
                   help="with --host c: only this case (repeatable; plant, controller, loop-gauss-seidel, "
                        "loop-jacobi, loop-jacobi-exchanged, hil)")
    c.add_argument("--repeat", type=int, default=1, help="with --host c: host runs per case (each must exit 0)")
    c.add_argument("--work", type=Path, default=None, help="with --host c: keep the runs in this folder")
    r = sub.add_parser("run", help="run a system TOML file")
    r.add_argument("system", type=Path, help="the system TOML file")
    r.add_argument("--out", type=Path, default=None, help="output folder (default runs/<system>-<time>)")
    r.add_argument("--stop-time", type=float, default=None, dest="stop_time_s", help="override stop_time_s")
    r.add_argument("--coupling", choices=COUPLINGS, default=None,
                   help="override experiment.coupling (jacobi: as fmpy.ssp steps an SSP archive)")
    r.add_argument("--set", action="append", default=[], dest="overrides", metavar="COMP.PARAM=VALUE",
                   help="override an FMU parameter (VALUE is a TOML scalar); repeatable")
    r.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR, help="where FMUs are looked up")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress bar, no summary line")
    r.add_argument("--no-rt-priority", action="store_false", dest="rt_priority",
                   help="real-time runs: keep the normal scheduling priority (default: try SCHED_FIFO, SCHED_RR, nice)")
    r.add_argument("--inject-stall", default=None, dest="inject_stall", metavar="DURATION_S,PERIOD_S",
                   help="fault injection: sleep DURATION_S every PERIOD_S of simulated time (e.g. 0.15,3)")
    t = sub.add_parser("table2", help="run the paper's Table II tests and compare with the paper")
    t.add_argument("--out", type=Path, default=Path("results"), help="output folder (results)")
    t.add_argument("--tests", default=None, help="comma-separated test numbers (default: all seven)")
    t.add_argument("--jobs", type=int, default=2, help="tests run at once, one process each (2)")
    t.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR, help="where FMUs are looked up")
    t.add_argument("--timeout", type=float, default=None, dest="timeout_s",
                   help="kill a test running longer than this many seconds (default: no limit)")
    d = sub.add_parser("demo", help="build, check, run Table II and print it")
    d.add_argument("--out", type=Path, default=Path("results"), help="output folder (results)")
    d.add_argument("--jobs", type=int, default=2, help="tests run at once (2)")
    d.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR, help=f"FMU folder ({DEFAULT_FMU_DIR})")
    co = sub.add_parser("collect", help="record the torque model's data set on the plant FMU")
    co.add_argument("--out", type=Path, default=Path("data/excitation.npz"), help="data set (.npz)")
    co.add_argument("--plant-fmu", type=Path, default=DEFAULT_FMU_DIR / "MicroIgesPlant.fmu", help="the plant FMU")
    co.add_argument("--seed", type=int, default=0, help="row subsample and plant noise seed (0)")
    co.add_argument("--plot", type=Path, default=Path("results/fig3_excitation.png"),
                    help="where the Fig. 3-style plot of the commanded motor values goes (results/fig3_excitation.png)")
    tr = sub.add_parser("train", help="train the torque networks on a data set (needs torch)")
    tr.add_argument("--data", type=Path, default=Path("data/excitation.npz"), help="data set (.npz)")
    tr.add_argument("--out", type=Path, default=Path("fmu_controller/data/torque_ann.npz"),
                    help="model file (.npz); the default is the model the controller FMU ships")
    tr.add_argument("--results", type=Path, default=Path("results"),
                    help="where table1.csv/.md and the Fig. 4-style plot go (results)")
    tr.add_argument("--seed", type=int, default=0, help="split and initialization seed (0)")
    be = sub.add_parser("bench", help="measure MPC step times per QP backend against the NLP reference")
    be.add_argument("--out", type=Path, default=Path("results/bench.json"), help="JSON file (results/bench.json)")
    be.add_argument("--steps", type=int, default=300, help="closed-loop steps per backend (300)")
    be.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR,
                    help=f"FMUs of the 30 s closed loop, built there if missing ({DEFAULT_FMU_DIR})")
    be.add_argument("--data", type=Path, default=Path("data/excitation.npz"),
                    help="data set the training is timed on, collected first if missing (data/excitation.npz)")
    be.add_argument("--quick", action="store_true", help="only the step times: no FMU closed loop, no training")
    em = sub.add_parser("emulate", help="serve the plant FMU as a robot over the HIL protocol (UDP, real time)")
    em.add_argument("--host", default="127.0.0.1", help="address to bind (127.0.0.1)")
    em.add_argument("--port", type=int, default=None, help="UDP port; 0 = any free one, printed at start "
                                                            "(default: the adapter's default port)")
    em.add_argument("--fmu", type=Path, default=DEFAULT_FMU_DIR / "MicroIgesPlant.fmu", help="the plant FMU")
    em.add_argument("--key-file", type=Path, default=None, dest="key_file",
                    help="pre-shared key file, mode 0600 (see hil-key); without one: loopback only")
    em.add_argument("--loss", type=float, default=0.0, help="probability a datagram is lost, each direction (0)")
    em.add_argument("--burst-loss", type=float, default=0.0, dest="burst_loss",
                    help="long-run fraction of datagrams lost in bursts, each direction (0)")
    em.add_argument("--burst-len", default="3,5", dest="burst_len", metavar="MIN,MAX",
                    help="datagrams per loss burst, uniform in MIN..MAX (3,5)")
    em.add_argument("--delay-ms", type=float, default=0.0, dest="delay_ms", help="one-way delay, ms (0)")
    em.add_argument("--jitter-ms", type=float, default=0.0, dest="jitter_ms",
                    help="each delay uniform in [D-J, D+J] ms, clipped at 0 (0)")
    em.add_argument("--reorder", type=float, default=0.0, help="probability a datagram is held back 15 ms (0)")
    em.add_argument("--duplicate", type=float, default=0.0, help="probability a datagram is sent twice (0)")
    em.add_argument("--seed", type=int, default=0, help="seed of the fault draws (0)")
    em.add_argument("--stall-motor", default=None, dest="stall_motor", metavar="M",
                    help="motor (R, e1, e2, W, j1) whose servo target freezes where it is at --stall-at")
    em.add_argument("--stall-at", type=float, default=None, dest="stall_at_s", metavar="S",
                    help="session time of the stall, s")
    em.add_argument("--tap-port", type=int, default=None, dest="tap_port", metavar="P",
                    help="copy every datagram the robot receives to 127.0.0.1:P (a sniffer)")
    em.add_argument("--summary-json", type=Path, default=None, dest="summary_json", metavar="F",
                    help="write the counters as JSON to F every second and at exit")
    em.add_argument("--hold-after-ms", type=float, default=100.0, dest="hold_after_ms",
                    help="no command for this long: states carry HOLDING (100)")
    hk = sub.add_parser("hil-key", help="write a fresh HIL pre-shared key file (mode 0600)")
    hk.add_argument("file", type=Path, help="the new key file (must not exist)")
    sw = sub.add_parser("sweep", help="run a parameter sweep or weight tuning (a sweep TOML) on Dask")
    sw.add_argument("sweep", type=Path, help="the sweep TOML file (see cosim.tools.sweep)")
    sw.add_argument("--out", type=Path, default=None, help="output folder (default runs/sweeps/<name>)")
    sw.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                    help="an existing Dask scheduler (default: a local cluster)")
    sw.add_argument("--workers", type=int, default=2, help="local cluster worker processes (2)")
    sw.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR, help="where FMUs are looked up")
    hs = sub.add_parser("hil-soak", help="test 2 through the robot emulator under fault scenarios, with verdicts")
    hs.add_argument("--out", type=Path, default=Path("results/hil_soak"), help="output folder (results/hil_soak)")
    hs.add_argument("--quick", action="store_true", help="only the first 10 s of every run (--stop-time 10)")
    hs.add_argument("--scenarios", default=None, metavar="A,B,...",
                    help="comma-separated scenarios (default: clean,loss10,burst,delay,stall,cpu,severe,forgery)")
    hs.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR, help="where FMUs are looked up")
    hs.add_argument("--timeout", type=float, default=None, dest="timeout_s",
                    help="kill a run after this many seconds (default 180 quick, 600 full)")
    hs.add_argument("--set", action="append", default=[], dest="overrides", metavar="COMP.PARAM=VALUE",
                    help="an FMU parameter for every run, the plant reference's too (e.g. controller.*); repeatable")
    hs.add_argument("--emulator-cmd", default=None, dest="emulator_cmd", metavar="CMD",
                    help="the robot emulator's command line, options appended (default: python -m cosim emulate)")
    ex = sub.add_parser("export-ssp", help="write a scenario as an SSP archive (SSD, FMUs, parameter set, HIL variant)")
    ex.add_argument("--test", type=int, default=2, help="the Table II scenario (2)")
    ex.add_argument("--out", type=Path, default=Path("build/TendonMpc.ssp"), help="archive (build/TendonMpc.ssp)")
    ex.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR, help="where the FMUs are taken from")
    return ap


def _sweep(args: argparse.Namespace) -> int:
    from cosim.tools.sweep import load_sweep, run_sweep

    cfg = load_sweep(args.sweep, fmu_dir=args.fmu_dir)
    out = args.out if args.out is not None else Path("runs") / "sweeps" / cfg.name

    def done(r) -> None:
        params = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in r.parameters.items())
        print(f"{r.key} {r.system.stem} [{params}]: {'cached' if r.cached else r.status} "
              f"({r.wall_time_s:.0f} s)", flush=True)

    result = run_sweep(cfg, out, scheduler=args.scheduler, workers=args.workers, fmu_dir=args.fmu_dir,
                       progress=True, on_done=done)
    print(f"wrote {result.csv_path}, {result.png_path} ({len(result.results)} runs, {result.n_failed} failed)")
    if result.tuning is not None:
        print(result.tuning.md_path.read_text())
        print(f"wrote {result.tuning.md_path}, {result.tuning.json_path}")
        return 0 if result.tuning.best is not None else 1
    return 0 if result.n_failed == 0 else 1


def _hil_soak(args: argparse.Namespace) -> int:
    import shlex

    from cosim.tools.hil_soak import SoakConfig, parse_scenarios, run_soak
    from cosim.tools.soak_report import verdict_table

    extra = {"emulator_cmd": tuple(shlex.split(args.emulator_cmd))} if args.emulator_cmd else {}
    config = SoakConfig(out_dir=args.out, quick=args.quick, scenarios=parse_scenarios(args.scenarios),
                        fmu_dir=args.fmu_dir, run_timeout_s=args.timeout_s, overrides=tuple(args.overrides), **extra)
    result = run_soak(config, say=lambda line: print(line, file=sys.stderr, flush=True))
    print(verdict_table(result.rows, result.checks))
    print(f"wrote {result.json_path}, {result.md_path}" + (f", {result.png_path}" if result.png_path else ""))
    return 0 if result.all_passed else 1


def _export_ssp(args: argparse.Namespace) -> int:
    from cosim.tools.ssp_export import export_ssp

    e = export_ssp(args.out, test=args.test, fmu_dir=args.fmu_dir)
    print(f"wrote {e.path}: {', '.join(e.ssds)}; {', '.join(e.resources)}; {e.connections} connections, "
          f"{e.parameters} parameters")
    return 0


def _build(args: argparse.Namespace) -> int:
    from cosim.packaging.fmu_build import build_all

    total = 0
    for o in build_all(args.out):
        print(f"built {o.path} ({len(o.problems)} problems)")
        for p in o.problems:
            print(f"  {p}")
        total += len(o.problems)
    from fmu_controller.compiled_function import default_cache_dir
    from fmu_controller.mpc import precompile

    compiled = precompile()  # already compiled by the build, which ships them in TendonMpc.fmu
    missing = [f for f in compiled if not f.compiled]
    state = "compiled" if not missing else f"{len(missing)} interpreted ({missing[0].reason})"
    print(f"controller step functions: {state} (in TendonMpc.fmu; cache {default_cache_dir()})")
    return min(total, _MAX_EXIT)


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
    from cosim.core.master import run_system
    from cosim.core.supervision import StallInjection
    from cosim.core.system import load_system

    stall = StallInjection.parse(args.inject_stall) if args.inject_stall is not None else None
    system = load_system(args.system, overrides=args.overrides, stop_time_s=args.stop_time_s,
                         coupling=args.coupling, fmu_dir=args.fmu_dir)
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
        print(f"{result.status}: {result.steps} steps in {result.wall_time_s:.2f} s -> {result.csv_path}"
              f" ({result.stop_reason}{paced})")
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
        s = report.summary
        print(f"tracking report ({s['status']}): {report.summary_path}; T_act = {s['T_act_s']} s, "
              f"err_max = {s['err_max_mm']} mm, violations = {s['violations']}")
    return 0


def _table2(args: argparse.Namespace) -> int:
    from cosim.paper.table2 import parse_tests, run_table2

    tests = parse_tests(args.tests) if args.tests is not None else None
    result = run_table2(args.out, tests=tests, jobs=args.jobs, fmu_dir=args.fmu_dir, timeout_s=args.timeout_s,
                        progress=True,
                        on_done=lambda o: print(f"test {o.test}: {o.error or 'done'} in {o.wall_time_s:.0f} s",
                                                flush=True))
    print(result.md_path.read_text())
    print(f"wrote {result.csv_path}, {result.md_path}, {result.png_path}")
    return 0 if result.all_completed else 1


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

    run_bench(args.out, steps=args.steps, fmu_dir=None if args.quick else args.fmu_dir,
              train_data=None if args.quick else args.data, echo=print)
    return 0


def _burst_len(text: str) -> tuple[int, int]:
    try:
        lo, hi = (int(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"emulate: --burst-len: expected MIN,MAX (two integers), got {text!r}") from None
    return lo, hi


def _emulate(args: argparse.Namespace) -> int:
    """Serve until SIGINT/SIGTERM; the bound address goes to stdout first, the counters last."""
    import signal
    import threading

    from cosim.hil.emulator import EmulatorConfig, FaultConfig, FmuPlant, RobotEmulator
    from cosim.hil.errors import HilConfigError, HilError
    from cosim.hil.keys import load_key
    from cosim.hil.spec import DEFAULT_PORT

    try:
        faults = FaultConfig(loss=args.loss, burst_loss=args.burst_loss, burst_len=_burst_len(args.burst_len),
                             delay_s=args.delay_ms / 1e3, jitter_s=args.jitter_ms / 1e3, reorder=args.reorder,
                             duplicate=args.duplicate, seed=args.seed)
        config = EmulatorConfig(host=args.host, port=DEFAULT_PORT if args.port is None else args.port,
                                hold_after_s=args.hold_after_ms / 1e3, faults=faults,
                                psk=load_key(args.key_file) if args.key_file is not None else None,
                                stall_motor=args.stall_motor, stall_at_s=args.stall_at_s, tap_port=args.tap_port)
    except HilConfigError as exc:
        raise ConfigError(f"emulate: {exc}") from exc
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    plant = None
    emulator = None

    def write_summary() -> None:
        if args.summary_json is not None and emulator is not None:
            try:
                emulator.write_summary(args.summary_json)
            except OSError as exc:
                log.error("cannot write %s: %s", args.summary_json, exc)

    try:
        plant = FmuPlant(args.fmu, step_s=config.step_s)
        emulator = RobotEmulator(config, plant)
        with emulator:
            host, port = emulator.address
            print(f"emulator listening on {host}:{port}", flush=True)
            write_summary()
            emulator.serve(stop.is_set, periodic=write_summary)
            print(f"emulator stopped: {emulator.summary()}", flush=True)
    except HilConfigError as exc:
        raise ConfigError(f"emulate: {exc}") from exc
    except HilError as exc:
        print(f"emulate: {exc}", file=sys.stderr)
        return 1
    finally:
        write_summary()  # at exit too: SIGTERM/SIGINT end serve() through the stop event
        if plant is not None:
            plant.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def _hil_key(args: argparse.Namespace) -> int:
    from cosim.hil.errors import KeyFileError
    from cosim.hil.keys import write_key_file

    try:
        path = write_key_file(args.file)
    except KeyFileError as exc:
        raise ConfigError(f"hil-key: {exc}") from exc
    print(f"wrote a new 32-byte HIL key to {path} (mode 0600); give the same file to the adapter "
          f"(plant.key_file) and to the robot driver (--key-file)")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv``, run the command, return its exit code (never calls sys.exit itself)."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        commands = {"build": _build, "check": _check, "run": _run, "table2": _table2, "demo": _demo,
                    "collect": _collect, "train": _train,
                    "bench": _bench, "emulate": _emulate, "hil-key": _hil_key, "sweep": _sweep,
                    "export-ssp": _export_ssp, "hil-soak": _hil_soak}
        return commands[args.command](args)
    except ConfigError as exc:
        print(f"configuration error: {exc}", file=sys.stderr)
        return 2
    except BundleConflictError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except RunFailed as exc:
        print(f"run failed: {exc}\n  rows kept in {exc.result.csv_path}, status in "
              f"{exc.result.run_json_path}", file=sys.stderr)
        # 3 only when the supervisor ended the run (not for another failure during its grace time)
        return EXIT_SUPERVISED_STOP if exc.result.status.startswith("failed: supervised stop:") else 1
    except BuildError as exc:
        print(f"build error: {exc}", file=sys.stderr)
        return 1
    except HostError as exc:
        print(f"C host error: {exc}", file=sys.stderr)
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

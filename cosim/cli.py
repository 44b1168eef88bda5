"""Command line: ``python -m cosim build | check | run | table2 | demo | collect | train | bench | emulate |
hil-key | hil-check | sweep | held-out | export-ssp | cross-check | hil-soak | platform-check``
(also installed as ``tendon-cosim``). This module parses and maps errors to exit codes; each
command's handler is in :mod:`cosim.cli_commands`.

- ``build [--out DIR] [--native] [--fmi 2|3]``: every registered FMU (default ``build/fmus``) and the
  controller in C, TendonMpcNative.fmu (FMI 2.0) and TendonMpcNative3.fmu (FMI 3.0; ``--fmi``: one); no C
  compiler: said in one line (``--native``: only those, a build error). Exit code = number of
  validation problems (a build error, a missing script included, is exit 1).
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
  stopped the run; the reason is printed: ``run failed: supervised stop: <reason>``). With a HIL
  adapter the summary line (or the failure message) ends with every non-zero link counter
  (``link: auth_dropped=3, stale_samples=12 (protocol 3, tick_ms 10)``; run.json ``"link"``).
- ``table2 [--out results] [--tests 1,2,...] [--jobs 2]``: the paper's Table II tests, each in
  its own process (:mod:`cosim.paper.table2`); exit 0 when every test completed, else 1.
- ``demo [--out results]``: build, check, run Table II and print the table (:mod:`cosim.paper.demo`);
  exit 1 when the controller or the plant FMU cannot be built.
- ``collect [--out data/excitation.npz]``: the excitation protocol on the plant FMU, saved as
  the torque model's data set (:func:`cosim.paper.collect.collect`).
- ``train [--data data/excitation.npz] [--out models/torque_ann.npz]``: fit the torque networks
  (:func:`fmu_controller.torque_training.train`; needs torch) and print the RMSE per motor.
- ``emulate [--port P] [--host H] [--fmu F] [--key-file F] [--protocol {2,3}] [--tick-ms T] [--brake-decel A]
  [--restart-at S ... --restart-gap-ms G] [--loss F] [--burst-loss F --burst-len MIN,MAX]
  [--delay-ms D] [--jitter-ms J] [--reorder F] [--duplicate F] [--seed S] [--stall-motor M --stall-at S]
  [--tap-port P] [--summary-json F] [--no-rt-priority]``: the plant FMU behind the HIL protocol (v3, or
  v2 with ``--protocol 2``), ticking on the wall clock every T ms (10; the plant model in process for
  another tick: the FMU's step is fixed at 10 ms), with injected faults and simulated driver
  restarts (:mod:`cosim.hil.emulator`), at a real-time priority where the OS allows it, as the
  master; prints ``emulator listening on
  HOST:PORT``, serves until SIGINT or SIGTERM, prints its counters (and writes them to the summary
  JSON every second and at exit); exit 0, 1 if it cannot start, 2 for a bad option or key file.
- ``hil-check [--port P] [--host H] [--key-file F] [--timeout S] [--json F] [--restart-check]``: act as
  the adapter and test a running robot driver against every obligation of the HIL protocol v3
  (:mod:`cosim.hil.conformance`); one ``PASS name`` / ``FAIL name: expected ..., got ...`` line per
  check; the robot moves (within 0.05 rad of where it stands, below 1 rad/s); exit 0 when every
  check passed, 1 when one failed, 2 for a bad option or key file.
- ``hil-key F [--force]``: write a fresh 32-byte HIL key (64 hex digits) to the new file F, mode
  0600; exit 0, 2 if F exists or cannot be created, or lies in a git work tree (where ``git add .``
  could commit it) without ``--force``.

- ``sweep SWEEP.toml [--out DIR] [--scheduler tcp://HOST:PORT] [--workers N]``: a parameter
  sweep or weight tuning, one co-simulation process per task on Dask (:mod:`cosim.tools.sweep`);
  results.csv/.png (and tuning.md/.json) in DIR (default ``runs/sweeps/<name>``), resumable;
  exit 0 when every run completed (tuning: a feasible best was found), else 1.
- ``held-out [--weights [LABEL:]w_p=V,...|PRESET] [--paths N] [--seed S] [--out DIR] [--stop-time S]``: the
  two scenarios and N seeded random paths with the paper's weights and each given set
  (:mod:`cosim.tools.sweep.held_out`); held_out.{csv,md,json,png}; exit 0 when every given set
  meets the target (0 violations, errors no worse than the paper's weights), 1 when one misses it.
- ``export-ssp [--test N] [--out build/TendonMpc.ssp] [--fmu-dir DIR]``: the scenario as an SSP
  archive with its HIL variant (:mod:`cosim.tools.ssp_export`).
- ``cross-check --out DIR [--fmu-dir DIR] [--stop-time 0.2]``: the FMI compatibility files (:mod:`cosim.tools.cross_check`).
- ``hil-soak [--out results/hil_soak] [--quick] [--scenarios a,b,...] [--fmu-dir DIR] [--timeout S]
  [--set COMP.PARAM=VALUE ...] [--emulator-cmd CMD]``: test 2 through the emulator under each fault scenario, every run in a
  child (:mod:`cosim.tools.hil_soak`); one line per scenario start and end on stderr; soak.json/.md/.png
  in --out; prints the verdict table; exit 0 when every target holds, 1 when one does not, 2 a
  bad option.
- ``platform-check``: the native FMU's win64 and aarch64 binaries against linux64 (:mod:`cosim.cli_platform_commands`).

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
import logging
import os
import sys
from pathlib import Path
from typing import Sequence

from cosim.cli_commands import COMMANDS, add_cross_check
from cosim.cli_hil_args import add_emulate, add_hil_check, add_hil_key, add_hil_soak
from cosim.cli_platform_commands import add_platform_check
from cosim.core.errors import BuildError, BundleConflictError, ConfigError, HostError, RunFailed
from cosim.core.link_report import summary_line
from cosim.core.paths import DEFAULT_FMU_DIR

#: ``run`` (and ``hil-soak``'s children): a component's supervisor stopped the run.
EXIT_SUPERVISED_STOP = 3


def _parser() -> argparse.ArgumentParser:
    """The command line: global options, then one subparser per command (in the help's order)."""
    ap = argparse.ArgumentParser(prog="python -m cosim", description="Micro-IGES MPC co-simulation")
    ap.add_argument("-v", "--verbose", action="store_true", help="debug logging (FMU messages too)")
    sub = ap.add_subparsers(dest="command", required=True)
    _add_build(sub)
    _add_variables(sub)
    _add_check(sub)
    _add_run(sub)
    _add_table2(sub)
    _add_demo(sub)
    _add_collect(sub)
    _add_train(sub)
    _add_bench(sub)
    add_emulate(sub)
    add_hil_key(sub)
    add_hil_check(sub)
    _add_sweep(sub)
    _add_held_out(sub)
    add_hil_soak(sub)
    _add_export_ssp(sub)
    add_cross_check(sub)
    add_platform_check(sub)
    return ap


def _add_build(sub: argparse._SubParsersAction) -> None:
    """``build``'s arguments."""
    b = sub.add_parser("build", help="build every registered FMU")
    b.add_argument("--out", type=Path, default=DEFAULT_FMU_DIR, help=f"output folder ({DEFAULT_FMU_DIR})")
    b.add_argument("--native", action="store_true",
                   help="build only TendonMpcNative.fmu (the controller in C, no Python on the host)")
    b.add_argument("--fmi", type=int, choices=(2, 3), action="append", default=None, dest="fmi_versions",
                   help="the native controller's FMI version: 2 (TendonMpcNative.fmu), 3 (TendonMpcNative3.fmu); "
                        "repeatable; default both")


def _add_variables(sub: argparse._SubParsersAction) -> None:
    """``variables``' arguments."""
    v = sub.add_parser("variables", help="every FMU's variables as Markdown, from the variable tables")
    v.add_argument("--out", type=Path, default=None, help="write it to this file (docs/variables.md) instead of stdout")


def _add_check(sub: argparse._SubParsersAction) -> None:
    """``check``'s arguments."""
    c = sub.add_parser("check", help="validate every FMU in a folder (exit code = problems)")
    c.add_argument("--dir", type=Path, default=DEFAULT_FMU_DIR, help=f"FMU folder ({DEFAULT_FMU_DIR})")
    c.add_argument("--host", choices=("c",), default=None,
                   help="also run every FMU through our C importer and compare with the fmpy master")
    c.add_argument("--case", action="append", default=[], dest="cases",
                   help="with --host c: only this case (repeatable; plant, controller, loop-gauss-seidel, "
                        "loop-jacobi, loop-jacobi-exchanged, hil)")
    c.add_argument("--repeat", type=int, default=1, help="with --host c: host runs per case (each must exit 0)")
    c.add_argument("--work", type=Path, default=None, help="with --host c: keep the runs in this folder")


def _add_run(sub: argparse._SubParsersAction) -> None:
    """``run``'s arguments."""
    from cosim.core.system_records import COUPLINGS

    r = sub.add_parser("run", help="run a system TOML file")
    r.add_argument("system", type=Path, help="the system TOML file")
    r.add_argument("--out", type=Path, default=None, help="output folder (default runs/<system>-<time>)")
    r.add_argument("--stop-time", type=float, default=None, dest="stop_time_s", help="override stop_time_s")
    r.add_argument("--coupling", choices=COUPLINGS, default=None,
                   help="override experiment.coupling (jacobi: as fmpy.ssp steps an SSP archive)")
    r.add_argument("--set", action="append", default=[], dest="overrides", metavar="COMP.PARAM=VALUE",
                   help="override an FMU parameter (VALUE is a TOML scalar); repeatable")
    r.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR, help="where FMUs are looked up")
    r.add_argument("--fmu", action="append", default=[], dest="fmus", metavar="COMP=FILE.fmu",
                   help="run component COMP with this FMU instead of the file's (repeatable), "
                        "e.g. controller=TendonMpcNative.fmu")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress bar, no summary line")
    r.add_argument("--no-rt-priority", action="store_false", dest="rt_priority",
                   help="real-time runs: keep the normal scheduling priority (default: try SCHED_FIFO, SCHED_RR, nice)")
    r.add_argument("--inject-stall", default=None, dest="inject_stall", metavar="DURATION_S,PERIOD_S",
                   help="fault injection: sleep DURATION_S every PERIOD_S of simulated time (e.g. 0.15,3)")


def _add_table2(sub: argparse._SubParsersAction) -> None:
    """``table2``'s arguments."""
    t = sub.add_parser("table2", help="run the paper's Table II tests and compare with the paper")
    t.add_argument("--out", type=Path, default=Path("results"), help="output folder (results)")
    t.add_argument("--tests", default=None, help="comma-separated test numbers (default: all seven)")
    t.add_argument("--jobs", type=int, default=2, help="tests run at once, one process each (2)")
    t.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR, help="where FMUs are looked up")
    t.add_argument("--timeout", type=float, default=None, dest="timeout_s",
                   help="kill a test running longer than this many seconds (default: no limit)")
    t.add_argument("--controller", choices=("python", "native"), default="python",
                   help="the controller FMU: TendonMpc.fmu (python: the pythonfmu unit, default) or TendonMpcNative.fmu "
                        "(native); both run the same C core")
    t.add_argument("--weights", default="paper",
                   help="the controller's weight preset (paper); another preset also runs the paper's weights "
                        "into OUT/paper_weights and prints the two beside the paper's")


def _add_demo(sub: argparse._SubParsersAction) -> None:
    """``demo``'s arguments."""
    d = sub.add_parser("demo", help="build, check, run Table II and print it")
    d.add_argument("--out", type=Path, default=Path("results"), help="output folder (results)")
    d.add_argument("--jobs", type=int, default=2, help="tests run at once (2)")
    d.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR, help=f"FMU folder ({DEFAULT_FMU_DIR})")


def _add_collect(sub: argparse._SubParsersAction) -> None:
    """``collect``'s arguments."""
    co = sub.add_parser("collect", help="record the torque model's data set on the plant FMU")
    co.add_argument("--out", type=Path, default=Path("data/excitation.npz"), help="data set (.npz)")
    co.add_argument("--plant-fmu", type=Path, default=DEFAULT_FMU_DIR / "MicroIgesPlant.fmu", help="the plant FMU")
    co.add_argument("--seed", type=int, default=0, help="row subsample and plant noise seed (0)")
    co.add_argument("--plot", type=Path, default=Path("results/fig3_excitation.png"),
                    help="where the Fig. 3-style plot of the commanded motor values goes (results/fig3_excitation.png)")


def _add_train(sub: argparse._SubParsersAction) -> None:
    """``train``'s arguments."""
    tr = sub.add_parser("train", help="train the torque networks on a data set (needs torch)")
    tr.add_argument("--data", type=Path, default=Path("data/excitation.npz"), help="data set (.npz)")
    tr.add_argument("--out", type=Path, default=Path("fmu_controller/data/torque_ann.npz"),
                    help="model file (.npz); the default is the model the controller FMU ships")
    tr.add_argument("--results", type=Path, default=Path("results"),
                    help="where table1.csv/.md and the Fig. 4-style plot go (results)")
    tr.add_argument("--seed", type=int, default=0, help="split and initialization seed (0)")


def _add_bench(sub: argparse._SubParsersAction) -> None:
    """``bench``'s arguments."""
    be = sub.add_parser("bench", help="measure MPC step times per QP backend against the NLP reference")
    be.add_argument("--out", type=Path, default=Path("results/bench.json"), help="JSON file (results/bench.json)")
    be.add_argument("--steps", type=int, default=300, help="closed-loop steps per backend (300)")
    be.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR,
                    help=f"FMUs of the 30 s closed loop, built there if missing ({DEFAULT_FMU_DIR})")
    be.add_argument("--data", type=Path, default=Path("data/excitation.npz"),
                    help="data set the training is timed on, collected first if missing (data/excitation.npz)")
    be.add_argument("--quick", action="store_true", help="only the step times: no FMU closed loop, no training")
    be.add_argument("--no-native", action="store_true", dest="no_native",
                    help="leave out the native controller FMU (its step times and closed loop)")
    be.add_argument("--horizons", default=None, metavar="N,N,...",
                    help="also time the default backend at these horizons N (5..40), e.g. 10,20,30")


def _add_sweep(sub: argparse._SubParsersAction) -> None:
    """``sweep``'s arguments."""
    sw = sub.add_parser("sweep", help="run a parameter sweep or weight tuning (a sweep TOML) on Dask")
    sw.add_argument("sweep", type=Path, help="the sweep TOML file (see cosim.tools.sweep)")
    sw.add_argument("--out", type=Path, default=None, help="output folder (default runs/sweeps/<name>)")
    sw.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                    help="an existing Dask scheduler (default: a local cluster)")
    sw.add_argument("--workers", type=int, default=2, help="local cluster worker processes (2)")
    sw.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR, help="where FMUs are looked up")


def _add_held_out(sub: argparse._SubParsersAction) -> None:
    """``held-out``'s arguments (numbers as text: the library names a bad one)."""
    h = sub.add_parser("held-out", help="paths the tuning never saw, with the paper's weights and with others")
    h.add_argument("--weights", action="append", default=[], metavar="[LABEL:]w_p=V,w_s=V,... | PRESET",
                   help="a weight set beside the paper's, or a weight preset such as tuned (repeatable)")
    h.add_argument("--paths", default="6", help="seeded random held-out paths beside the two scenarios (6)")
    h.add_argument("--seed", default="0", help="the seed of the held-out paths (0)")
    h.add_argument("--out", type=Path, default=Path("runs/held_out"), help="output folder (runs/held_out)")
    h.add_argument("--stop-time", default=None, dest="stop_time_s", help="stop every run at S s (default: its path's end)")
    h.add_argument("--no-scenarios", action="store_false", dest="scenarios",
                   help="only the random paths, without systems/ellipse_offcentre and suture_zigzag")
    h.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="an existing Dask scheduler (default: a local cluster)")
    h.add_argument("--workers", default="2", help="local cluster worker processes (2)")
    h.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR, help="where FMUs are looked up")


def _add_export_ssp(sub: argparse._SubParsersAction) -> None:
    """``export-ssp``'s arguments."""
    ex = sub.add_parser("export-ssp", help="write a scenario as an SSP archive (SSD, FMUs, parameter set, HIL variant)")
    ex.add_argument("--test", type=int, default=2, help="the Table II scenario (2)")
    ex.add_argument("--out", type=Path, default=Path("build/TendonMpc.ssp"), help="archive (build/TendonMpc.ssp)")
    ex.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR, help="where the FMUs are taken from")


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv``, run the command, return its exit code (never calls sys.exit itself)."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        return COMMANDS[args.command](args)
    except (ConfigError, BundleConflictError) as exc:
        print(f"{'configuration error' if isinstance(exc, ConfigError) else 'error'}: {exc}", file=sys.stderr)
        return 2
    except RunFailed as exc:
        link = summary_line(exc.result.link)
        print(f"run failed: {exc}\n  rows kept in {exc.result.csv_path}, status in "
              f"{exc.result.run_json_path}" + (f"\n  {link}" if link else ""), file=sys.stderr)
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

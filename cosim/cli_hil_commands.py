"""The handlers of the HIL subcommands: ``emulate`` (the robot emulator), ``hil-key``,
``hil-check`` (the conformance checker a driver author runs) and ``hil-soak``.

Each handler takes the parsed arguments, delegates to :mod:`cosim.hil` (or, for the soak,
:mod:`cosim.tools.hil_soak`) and prints what it did; a :mod:`cosim.hil` configuration error becomes
a :class:`~cosim.core.errors.ConfigError` naming the subcommand. :data:`HIL_COMMANDS` maps each
subcommand to its handler; :mod:`cosim.cli_commands` merges them into every subcommand's table.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from typing import Callable, Mapping

from cosim.core.errors import ConfigError

log = logging.getLogger(__name__)


def _burst_len(text: str) -> tuple[int, int]:
    try:
        lo, hi = (int(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"emulate: --burst-len: expected MIN,MAX (two integers), got {text!r}") from None
    return lo, hi


def _emulator_config(args: argparse.Namespace):
    """The :class:`~cosim.hil.emulator.EmulatorConfig` of ``emulate``'s options (ConfigError naming a bad one)."""
    from cosim.hil.emulator import EmulatorConfig, FaultConfig
    from cosim.hil.errors import HilConfigError
    from cosim.hil.keys import load_key
    from cosim.hil.spec import DEFAULT_PORT

    try:
        faults = FaultConfig(loss=args.loss, burst_loss=args.burst_loss, burst_len=_burst_len(args.burst_len),
                             delay_s=args.delay_ms / 1e3, jitter_s=args.jitter_ms / 1e3, reorder=args.reorder,
                             duplicate=args.duplicate, seed=args.seed)
        return EmulatorConfig(host=args.host, port=DEFAULT_PORT if args.port is None else args.port,
                              hold_after_s=args.hold_after_ms / 1e3, faults=faults,
                              psk=load_key(args.key_file) if args.key_file is not None else None,
                              stall_motor=args.stall_motor, stall_at_s=args.stall_at_s, tap_port=args.tap_port,
                              protocol=args.protocol, tick_ms=args.tick_ms, brake_decel_rad_s2=args.brake_decel,
                              restart_at_s=tuple(args.restart_at), restart_gap_ms=args.restart_gap_ms)
    except HilConfigError as exc:
        raise ConfigError(f"emulate: {exc}") from exc


def _emulate(args: argparse.Namespace) -> int:
    """Serve until SIGINT/SIGTERM; the bound address goes to stdout first, the counters last."""
    import signal
    import threading

    from cosim.core.realtime import GC_MIN_SLACK_S, RealtimeSection
    from cosim.hil.emulated_plant import plant_for_tick
    from cosim.hil.emulator import RobotEmulator
    from cosim.hil.errors import HilConfigError, HilError

    config = _emulator_config(args)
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
        plant = plant_for_tick(args.fmu, config.tick_ms)
        emulator = RobotEmulator(config, plant)
        with emulator, RealtimeSection(priority=args.rt_priority) as section:
            # The emulated robot stands for hardware with its own real-time controller: like the
            # master, it runs at a real-time priority where the OS allows it, with the collector
            # frozen, so that a busy machine does not stop its servo (at a 1 ms tick, a loaded
            # machine made it late on 18 % of its ticks at normal priority).
            host, port = emulator.address
            print(f"emulator listening on {host}:{port}", flush=True)
            write_summary()

            def every_second() -> None:
                write_summary()
                section.collect_young(GC_MIN_SLACK_S)  # young objects only: well under a tick

            emulator.serve(stop.is_set, periodic=every_second)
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
    from cosim.hil.keys import git_work_tree, write_key_file

    try:
        path = write_key_file(args.file, allow_work_tree=args.force)
    except KeyFileError as exc:
        raise ConfigError(f"hil-key: {exc}") from exc
    root = git_work_tree(path)
    inside = f"; it is inside the git work tree {root} (--force): keep it out of every commit" if root else ""
    print(f"wrote a new 32-byte HIL key to {path} (mode 0600); give the same file to the adapter "
          f"(plant.key_file) and to the robot driver (--key-file){inside}")
    return 0


def _hil_check(args: argparse.Namespace) -> int:
    """Run the conformance checks, one line each as it ends; exit 0 only if all passed."""
    from cosim.hil.conformance import CheckerConfig, check_driver
    from cosim.hil.errors import HilConfigError
    from cosim.hil.keys import load_key

    try:
        config = CheckerConfig(host=args.host, port=args.port, timeout_s=args.timeout_s,
                               psk=load_key(args.key_file) if args.key_file is not None else None,
                               restart_check=args.restart_check)
        results = check_driver(config, report=lambda r: print(r.line(), flush=True),
                               restart_prompt=lambda text: print(text, file=sys.stderr, flush=True))
    except HilConfigError as exc:
        raise ConfigError(f"hil-check: {exc}") from exc
    failed = [r.name for r in results if not r.passed]
    print(f"hil-check: {len(results) - len(failed)} of {len(results)} checks passed"
          + (f"; failed: {', '.join(failed)}" if failed else ""), flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps([r.as_dict() for r in results], indent=2) + "\n")
    return 0 if not failed else 1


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


#: The HIL subcommands' handlers, by the subcommand's name.
HIL_COMMANDS: Mapping[str, Callable[[argparse.Namespace], int]] = {
    "emulate": _emulate, "hil-key": _hil_key, "hil-check": _hil_check, "hil-soak": _hil_soak}

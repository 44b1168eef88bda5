"""``python -m cosim hil-soak``: test 2 through the robot emulator under faults, scenario by scenario.

Every scenario runs Table II test 2 (``systems/test2_hil.toml``) through ``python -m cosim emulate``
on loopback, each in its own child process (the master never shares a process with the soak, so
the pythonfmu exit-time crash and the master's real-time priority stay in the child):

1. the emulator: ``--port 0`` (the bound port is read from its ``emulator listening on HOST:PORT``
   line), ``--key-file K``, ``--summary-json F``, ``--seed``, plus the scenario's faults;
2. beside it, per scenario: two busy processes (``cpu``) or an :class:`~cosim.tools.soak_forgery.Attacker`
   on the emulator's ``--tap-port`` (``forgery``);
3. the master: ``python -m cosim run systems/test2_hil.toml --set plant.port=P --set
   plant.key_file=K`` (+ the scenario's options, e.g. ``--inject-stall 0.15,3`` for ``stall``);
   ``--quick``: ``--stop-time 10``;
4. the emulator is stopped with SIGTERM (it writes its summary at exit), the row is built from
   the files (:func:`cosim.tools.soak_rows.build_row`) and soak.json / soak.md are rewritten.

This module only puts the parts together: the scenarios (each one's faults and options) are
:data:`cosim.tools.soak_scenarios.SCENARIOS`, the children :mod:`cosim.tools.soak_processes`,
the rows :mod:`cosim.tools.soak_rows`, their targets :mod:`cosim.tools.soak_verdicts` and the
files written :mod:`cosim.tools.soak_report`.

The plant-FMU run of the same window (``systems/test2.toml``) runs once, first, and is reused
by later soaks while its run.json matches the window and the overrides and is newer than the FMUs
in ``fmu_dir``. The key is made with ``python -m cosim hil-key --force`` (``--out`` may lie in
the work tree: the default ``results/hil_soak`` does, git-ignored), or, if that command is missing,
written here: 32 random bytes as 64 hex digits, mode 0600.

Layout of ``--out``: ``hil.key``, ``plant/`` (the reference run), ``<scenario>/run/`` (the master's
output), ``<scenario>/emulator.json``, ``emulator.log``, ``master.log``, ``attacker.json``
(forgery), and soak.json, soak.md, soak.png. A scenario's folder is emptied before it runs, so
no file of an earlier soak can stand in for a missing one.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from cosim.core.errors import ConfigError
from cosim.core.paths import DEFAULT_FMU_DIR, REPO_ROOT
from cosim.tools.soak_forgery import Attacker, BusyLoad
from cosim.tools.soak_processes import LISTENING, EmulatorProcess, make_key, run_master
from cosim.tools.soak_report import SOAK_MD, SOAK_PNG, markdown, plot, write_json
from cosim.tools.soak_rows import build_row, failed_row, read_json
from cosim.tools.soak_scenarios import SCENARIOS, Scenario, parse_scenarios
from cosim.tools.soak_verdicts import Check, checks_for, verdict

__all__ = ["SYSTEM_HIL", "SYSTEM_PLANT", "QUICK_STOP_S", "FULL_STOP_S", "SEED", "SoakConfig", "SoakResult",
           "plant_reference", "run_scenario", "run_soak", "write_json_doc",
           # re-exported: the scenarios and the children
           "SCENARIOS", "Scenario", "parse_scenarios", "LISTENING", "make_key"]

SYSTEM_HIL = REPO_ROOT / "systems" / "test2_hil.toml"
SYSTEM_PLANT = REPO_ROOT / "systems" / "test2.toml"
QUICK_STOP_S = 10.0
FULL_STOP_S = 120.0  # test2's stop_time_s: the run ends at xi >= 1 (about 30 s) well before
SEED = 11


def _cosim(*sub: str) -> tuple[str, ...]:
    return (sys.executable, "-m", "cosim", *sub)


@dataclass(frozen=True, kw_only=True)
class SoakConfig:
    """What a soak runs.

    Attributes:
        out_dir: results folder.
        quick: only the first 10 s of every run (``--stop-time 10``).
        scenarios: names from :data:`SCENARIOS`, run in this order.
        fmu_dir: where the master and the emulator find the FMUs.
        emulator_cmd, master_cmd, key_cmd: the command lines started for the emulator, a run and
            the key (defaults: ``python -m cosim emulate | run | hil-key --force``); tests put fakes here.
        run_timeout_s: a master child running longer is killed (default 180 s quick, 600 s full).
        start_timeout_s: how long the emulator may take to print its address.
        overrides: ``COMP.PARAM=VALUE`` given to every run, the plant reference's too (so set only
            what both systems have, e.g. ``controller.*``).
    """

    out_dir: Path
    quick: bool = False
    scenarios: tuple[str, ...] = tuple(SCENARIOS)
    fmu_dir: Path = DEFAULT_FMU_DIR
    # the emulator's default protocol (3); the adapter negotiates it (its protocol parameter is auto)
    emulator_cmd: tuple[str, ...] = field(default_factory=lambda: _cosim("emulate"))
    master_cmd: tuple[str, ...] = field(default_factory=lambda: _cosim("run"))
    # --force: the key lives in --out on purpose (both children read it there; results/ and *.key are
    # git-ignored), and hil-key refuses a path in a git work tree without it.
    key_cmd: tuple[str, ...] = field(default_factory=lambda: _cosim("hil-key", "--force"))
    run_timeout_s: float | None = None
    start_timeout_s: float = 60.0
    overrides: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        parse_scenarios(",".join(self.scenarios))
        if self.run_timeout_s is not None and not self.run_timeout_s > 0:
            raise ConfigError(f"SoakConfig.run_timeout_s: expected a positive number of seconds, "
                              f"got {self.run_timeout_s!r}")

    @property
    def stop_time_s(self) -> float:
        return QUICK_STOP_S if self.quick else FULL_STOP_S

    @property
    def timeout_s(self) -> float:
        return self.run_timeout_s if self.run_timeout_s is not None else (180.0 if self.quick else 600.0)


@dataclass(frozen=True, kw_only=True)
class SoakResult:
    rows: tuple[dict[str, Any], ...]
    checks: Mapping[str, Sequence[Check]]
    json_path: Path
    md_path: Path
    png_path: Path | None

    @property
    def all_passed(self) -> bool:
        return bool(self.rows) and all(verdict(self.checks.get(r["scenario"], [])) == "pass" for r in self.rows)


def _window_args(config: SoakConfig) -> list[str]:
    """The options every run gets: the window, and the overrides."""
    sets = [arg for text in config.overrides for arg in ("--set", text)]
    return (["--stop-time", f"{QUICK_STOP_S:g}"] if config.quick else []) + sets


def plant_reference(config: SoakConfig, say: Callable[[str], None]) -> dict[str, Any] | None:
    """summary.json of the plant-FMU run of the soak's window (run now unless a matching one exists)."""
    out = config.out_dir / "plant"
    run = read_json(out / "run.json")
    summary = read_json(out / "summary.json")
    fmus = [Path(config.fmu_dir) / name for name in ("TendonMpc.fmu", "MicroIgesPlant.fmu")]
    newest_fmu = max((f.stat().st_mtime for f in fmus if f.is_file()), default=0.0)
    same = read_json(out / "overrides.json") == {"overrides": list(config.overrides)}
    if run is not None and summary is not None and run.get("status") == "completed" and same \
            and run.get("stop_time_s") == config.stop_time_s and (out / "run.json").stat().st_mtime > newest_fmu:
        say(f"plant reference: reusing {out}")
        return summary
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    say("plant reference: started")
    t = time.monotonic()
    argv = [*config.master_cmd, str(SYSTEM_PLANT), "--out", str(out), "--fmu-dir", str(config.fmu_dir),
            "--quiet", *_window_args(config)]
    code, error = run_master(argv, out / "master.log", config.timeout_s)
    write_json_doc(out / "overrides.json", {"overrides": list(config.overrides)})
    summary = read_json(out / "summary.json")
    state = error or ("completed" if code == 0 else f"exit {code}, see {out / 'master.log'}")
    say(f"plant reference: {state} in {time.monotonic() - t:.0f} s")
    return summary


def run_scenario(sc: Scenario, config: SoakConfig, *, key: Path, plant_summary: dict[str, Any] | None) \
        -> tuple[dict[str, Any], dict[str, Any] | None]:
    """Run one scenario; its row and (forgery) the attacker's report. Never raises for a failed run."""
    sdir = config.out_dir / sc.name
    if sdir.exists():
        shutil.rmtree(sdir)
    sdir.mkdir(parents=True)
    emu_json = sdir / "emulator.json"
    attacker = Attacker() if sc.forgery else None
    busy = BusyLoad(sc.busy_processes) if sc.busy_processes else None
    emu_argv = [*config.emulator_cmd, "--host", "127.0.0.1", "--port", "0", "--key-file", str(key),
                "--summary-json", str(emu_json), "--seed", str(SEED),
                "--fmu", str(Path(config.fmu_dir) / "MicroIgesPlant.fmu"), *sc.emulator_argv(config.quick)]
    if attacker is not None:
        emu_argv += ["--tap-port", str(attacker.tap_port)]
    error: str | None = None
    attack: dict[str, Any] | None = None
    emulator = EmulatorProcess(emu_argv, sdir / "emulator.log")
    try:
        port = emulator.port(config.start_timeout_s)
        if busy is not None:
            busy.start()
        if attacker is not None:
            attacker.start(("127.0.0.1", port))
        argv = [*config.master_cmd, str(SYSTEM_HIL), "--out", str(sdir / "run"), "--set", f"plant.port={port}",
                "--set", f"plant.key_file={json.dumps(str(key))}", "--fmu-dir", str(config.fmu_dir), "--quiet",
                *_window_args(config), *sc.master_args]
        _, error = run_master(argv, sdir / "master.log", config.timeout_s)
    except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
        error = f"{type(exc).__name__}: {exc}"
    finally:
        if attacker is not None:
            attacker.stop()
            attack = attacker.report()
            write_json_doc(sdir / "attacker.json", attack)
        if busy is not None:
            busy.stop()
        code = emulator.stop()
        if code not in (0, None) and error is None and not emu_json.is_file():
            error = f"the emulator exited with code {code} and wrote no summary (see {sdir / 'emulator.log'})"
    row = build_row(sc.name, run_dir=sdir / "run", emulator_json=emu_json, plant_summary=plant_summary, error=error)
    return row, attack


def write_json_doc(path: Path, doc: Any) -> None:
    path.write_text(json.dumps(doc, indent=2) + "\n")


def run_soak(config: SoakConfig, *, say: Callable[[str], None] = lambda _: None) -> SoakResult:
    """Run every scenario of ``config`` (see the module docstring); soak.json after each one.

    ``say`` gets one line per scenario start and end (the CLI prints them on stderr).
    A scenario that fails is a row with outcome ``failed``; the soak goes on with the next one.
    """
    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    key = make_key(out / "hil.key", config.key_cmd)
    plant_summary = plant_reference(config, say)
    rows: list[dict[str, Any]] = []
    checks: dict[str, list[Check]] = {}
    header = (f"HIL soak of test 2 ({'quick: first 10 s' if config.quick else 'full run'}), "
              f"scenarios {', '.join(config.scenarios)}\n")
    json_path = out / "soak.json"
    md_path = out / SOAK_MD
    png_path: Path | None = None
    try:
        for i, name in enumerate(config.scenarios, start=1):
            sc = SCENARIOS[name]
            say(f"[{i}/{len(config.scenarios)}] {name}: started ({sc.description})")
            t = time.monotonic()
            try:
                row, attack = run_scenario(sc, config, key=key, plant_summary=plant_summary)
            except Exception as exc:  # a bug in the soak itself must not cost the other scenarios' rows
                row, attack = failed_row(name, f"soak error: {type(exc).__name__}: {exc}"), None
            rows.append(row)
            emu = read_json(out / name / "emulator.json") or {}
            checks[name] = checks_for(row, forged_sent=attack["forged_sent"] if attack else None,
                                      v1_sent=attack["v1_sent"] if attack else None,
                                      v1_counted=emu.get("v1_datagrams"), tick_ms=sc.tick_ms,
                                      restarts=sc.restarts_before(config.stop_time_s, quick=config.quick))
            write_json(rows, out)
            md_path.write_text(markdown(rows, checks, header=header))
            say(f"[{i}/{len(config.scenarios)}] {name}: {row['outcome']} in {time.monotonic() - t:.0f} s, "
                f"{verdict(checks[name])}" + (f" ({row['stop_reason']})" if row["outcome"] == "failed" else ""))
    finally:
        if rows:
            md_path.write_text(markdown(rows, checks, header=header))
            png_path = plot(rows, out / SOAK_PNG)
        write_json(rows, out)
    return SoakResult(rows=tuple(rows), checks=checks, json_path=json_path, md_path=md_path, png_path=png_path)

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
   the files (:func:`cosim.tools.soak_report.build_row`) and soak.json / soak.md are rewritten.

Scenarios (:data:`SCENARIOS`): single faults (``clean`` … ``forgery``), faults that come
together (``delay_stall``, ``loss_delay_stall``, ``jitter_stall``, ``reorder_dup``), a simulated
driver-process restart (``restart``) and the robot tick rates real drivers use (``tick_1ms`` …
``tick_8ms``). Every one but ``severe`` and ``forgery`` is judged as a fault the link must
tolerate (:func:`cosim.tools.soak_report.checks_for`).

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
import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from cosim.core.errors import ConfigError
from cosim.core.paths import DEFAULT_FMU_DIR, REPO_ROOT
from cosim.tools.soak_forgery import Attacker, BusyLoad
from cosim.tools.soak_report import (SOAK_MD, SOAK_PNG, Check, build_row, checks_for, failed_row, markdown, plot,
                               read_json, verdict, write_json)

SYSTEM_HIL = REPO_ROOT / "systems" / "test2_hil.toml"
SYSTEM_PLANT = REPO_ROOT / "systems" / "test2.toml"
QUICK_STOP_S = 10.0
FULL_STOP_S = 120.0  # test2's stop_time_s: the run ends at xi >= 1 (about 30 s) well before
SEED = 11
LISTENING = re.compile(r"listening on (\S+):(\d+)")


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """One soak scenario: what is added to the emulator's and the master's command lines.

    ``quick_emulator_args``: the emulator's options in a ``--quick`` soak instead of
    ``emulator_args`` (None: the same), for a fault that would otherwise fall outside the 10 s window.
    """

    name: str
    description: str
    emulator_args: tuple[str, ...] = ()
    master_args: tuple[str, ...] = ()
    busy_processes: int = 0
    forgery: bool = False
    quick_emulator_args: tuple[str, ...] | None = None

    def emulator_argv(self, quick: bool) -> tuple[str, ...]:
        """The emulator's options of this scenario in a quick or a full soak."""
        return self.quick_emulator_args if quick and self.quick_emulator_args is not None else self.emulator_args

    @property
    def tick_ms(self) -> float | None:
        """The driver tick this scenario asks the emulator for (``--tick-ms``), ms; None: its default."""
        args = self.emulator_args
        return float(args[args.index("--tick-ms") + 1]) if "--tick-ms" in args else None

    def restarts_before(self, stop_s: float, *, quick: bool) -> int:
        """How many simulated driver restarts (``--restart-at S``) fall before ``stop_s``."""
        args = self.emulator_argv(quick)
        return sum(1 for flag, value in zip(args, args[1:]) if flag == "--restart-at" and float(value) < stop_s)


#: The master's stall of the combined scenarios: 50 ms every 5 s (``--inject-stall DURATION_S,PERIOD_S``).
_STALLS = ("--inject-stall", "0.05,5")
#: Driver restarts and ticks other than 10 ms exist only in protocol 3: the emulator refuses them
#: with ``--protocol 2``, which an ``--emulator-cmd`` may give (the last one counts).
_V3 = ("--protocol", "3")


def _tick(ms: int) -> Scenario:
    return Scenario(name=f"tick_{ms}ms", description=f"the driver ticks every {ms} ms",
                    emulator_args=(*_V3, "--tick-ms", str(ms)))


SCENARIOS: Mapping[str, Scenario] = {s.name: s for s in (
    Scenario(name="clean", description="no faults"),
    Scenario(name="loss10", description="10 % datagram loss each way", emulator_args=("--loss", "0.1")),
    Scenario(name="burst", description="10 % loss in bursts of 3-5",
             emulator_args=("--burst-loss", "0.1", "--burst-len", "3,5")),
    Scenario(name="delay", description="20 ms one-way delay, 5 ms jitter",
             emulator_args=("--delay-ms", "20", "--jitter-ms", "5")),
    Scenario(name="stall", description="the master sleeps 150 ms every 3 s",
             master_args=("--inject-stall", "0.15,3")),
    Scenario(name="cpu", description="two busy processes beside the run", busy_processes=2),
    # The design said motor W; measured on test 2, W's command moves 1.9 mrad (max 0.05 rad/s)
    # between 5 and 12 s, so a W stall there is invisible to any supervisor. R moves 26 rad at up
    # to 3.8 rad/s: its stall is the severe fault the scenario means (tripped in 0.20 s).
    Scenario(name="severe", description="motor R stalls at 5 s: a supervised stop",
             emulator_args=("--stall-motor", "R", "--stall-at", "5")),
    Scenario(name="forgery", description="a sniffer replays and forges what it sees", forgery=True),
    # Faults that come together: a delay is harmless alone and so is a late master step; together
    # they have made the loop oscillate, so pairs are judged as well as single faults.
    Scenario(name="delay_stall", description="15 ms one-way delay, the master sleeps 50 ms every 5 s",
             emulator_args=("--delay-ms", "15"), master_args=_STALLS),
    Scenario(name="loss_delay_stall", description="10 % loss and 15 ms delay each way, 50 ms stalls every 5 s",
             emulator_args=("--loss", "0.1", "--delay-ms", "15"), master_args=_STALLS),
    Scenario(name="jitter_stall", description="10 ± 8 ms one-way delay, 50 ms stalls every 5 s",
             emulator_args=("--delay-ms", "10", "--jitter-ms", "8"), master_args=_STALLS),
    Scenario(name="reorder_dup", description="10 % reordered, 10 % duplicated, 10 ms one-way delay",
             emulator_args=("--reorder", "0.1", "--duplicate", "0.1", "--delay-ms", "10")),
    # A restart at 15 s lies outside --quick's 10 s window: the quick soak restarts at 5 s.
    Scenario(name="restart", description="the driver process restarts (at 15 s; --quick: 5 s), 150 ms without a driver",
             emulator_args=(*_V3, "--restart-at", "15", "--restart-gap-ms", "150"),
             quick_emulator_args=(*_V3, "--restart-at", "5", "--restart-gap-ms", "150")),
    _tick(1), _tick(2), _tick(4), _tick(8),
)}


def parse_scenarios(text: str | None) -> tuple[str, ...]:
    """``"a,b"`` -> ("a", "b"), in the given order; None -> every scenario.

    Raises:
        ConfigError: an unknown or repeated name (the message lists the known ones).
    """
    if text is None:
        return tuple(SCENARIOS)
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in SCENARIOS]
    if unknown or not names:
        raise ConfigError(f"--scenarios: expected comma-separated names from {', '.join(SCENARIOS)}, "
                          f"got {text!r}" + (f" (unknown: {', '.join(unknown)})" if unknown else ""))
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ConfigError(f"--scenarios: expected every scenario once, got {', '.join(repeated)} repeated")
    return names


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


# --- children ------------------------------------------------------------------------------------

def make_key(path: Path, key_cmd: Sequence[str]) -> Path:
    """A key file at ``path`` (kept if it exists): by ``key_cmd PATH``, else 64 hex digits written here."""
    path = Path(path)
    if path.is_file():
        return path
    done = subprocess.run([*key_cmd, str(path)], stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=60)
    if done.returncode != 0 or not path.is_file():  # the command is missing (older tree): same format
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_hex(32) + "\n")
    os.chmod(path, 0o600)
    return path


class _Emulator:
    """The emulator child: started, its port read from stdout, stopped with SIGTERM."""

    def __init__(self, argv: Sequence[str], log_path: Path) -> None:
        self.log = log_path.open("w")
        self.proc = subprocess.Popen(list(argv), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=self.log, text=True, start_new_session=True)
        self._port: int | None = None
        self._seen = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:  # keeps draining so the pipe never fills
            self.log.write(line)
            self.log.flush()
            m = LISTENING.search(line)
            if m is not None and self._port is None:
                self._port = int(m.group(2))
                self._seen.set()
        self._seen.set()

    def port(self, timeout_s: float) -> int:
        self._seen.wait(timeout_s)
        if self._port is None:
            code = self.proc.poll()
            state = (f"exited with code {code} before printing 'listening on HOST:PORT'" if code is not None
                     else f"printed no 'listening on HOST:PORT' line within {timeout_s:g} s")
            raise RuntimeError(f"the emulator {state} (see {self.log.name})")
        return self._port

    def stop(self) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)  # it writes its summary JSON at exit
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(timeout=5)
        self.log.close()
        return self.proc.returncode


def _run_master(argv: Sequence[str], log_path: Path, timeout_s: float) -> tuple[int | None, str | None]:
    """(exit code, orchestration error or None). Exit 0 completed, 1 failed, 3 supervised stop:
    those are the run's own outcomes (run.json says which); anything else is an error."""
    with log_path.open("w") as log:
        proc = subprocess.Popen(list(argv), stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
        try:
            code = proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            return None, f"the run was killed after the {timeout_s:g} s timeout"
        except BaseException:  # Ctrl-C: its own session does not get the terminal's SIGINT
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            raise
    if code in (0, 1, 3):
        return code, None
    tail = log_path.read_text(errors="replace").strip().splitlines()[-3:]
    return code, f"the master exited with code {code}: {' / '.join(tail) or '(no output)'}"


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
    code, error = _run_master(argv, out / "master.log", config.timeout_s)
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
    emulator = _Emulator(emu_argv, sdir / "emulator.log")
    try:
        port = emulator.port(config.start_timeout_s)
        if busy is not None:
            busy.start()
        if attacker is not None:
            attacker.start(("127.0.0.1", port))
        argv = [*config.master_cmd, str(SYSTEM_HIL), "--out", str(sdir / "run"), "--set", f"plant.port={port}",
                "--set", f"plant.key_file={json.dumps(str(key))}", "--fmu-dir", str(config.fmu_dir), "--quiet",
                *_window_args(config), *sc.master_args]
        _, error = _run_master(argv, sdir / "master.log", config.timeout_s)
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

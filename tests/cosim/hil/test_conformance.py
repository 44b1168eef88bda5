"""The conformance checker (``python -m cosim hil-check``) against real drivers: the C driver
library's host program ``hil_robot_sim`` at ticks of 1, 4 and 10 ms and the v3 emulator at 4, 8
and 10 ms (each restarted when the restart check asks), and the C driver behind a small tampering relay that breaks one obligation at a
time, to show the checker reports that obligation as FAIL. Plus the checker's own pieces: the
test motion's bounds, the result lines, the settings' errors, the command line."""

from __future__ import annotations

import json
import os
import select
import shutil
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from cosim.cli import main
from cosim.hil import keys
from cosim.hil.conformance import (BRAKE_DECEL_RAD_S2, CHECK_NAMES, MAX_EXCURSION_RAD, MAX_SPEED_RAD_S, CheckerConfig,
                                   CheckResult, ConformanceError, check_driver, swing)
from cosim.hil.errors import HilConfigError
from cosim.hil import protocol as P
from cosim.hil.protocol import HEADER, Kind, PAYLOAD_FORMATS, brake_step

REPO = Path(__file__).resolve().parents[3]
DRIVER_C = REPO / "cosim" / "hil" / "driver_c"


@pytest.fixture(scope="module")
def robot_sim(tmp_path_factory) -> Path:
    """hil_robot_sim built from cosim/hil/driver_c (a C compiler is required: no compiler is a failure)."""
    cc = shutil.which("cc") or shutil.which("gcc")
    assert cc, "no C compiler (cc or gcc) to build hil_robot_sim"
    out = tmp_path_factory.mktemp("hil_robot_sim") / "hil_robot_sim"
    subprocess.run([cc, "-O2", "-std=c99", "-o", str(out), str(DRIVER_C / "hil_robot_sim.c"),
                    str(DRIVER_C / "hil_driver.c"), "-lm"], check=True, capture_output=True, timeout=120)
    return out


class Sim:
    """hil_robot_sim as a child process on a free loopback port; :meth:`restart` keeps the port."""

    def __init__(self, exe: Path, tick_ms: float) -> None:
        self.exe, self.tick_ms = exe, tick_ms
        self.port = 0
        self.proc = self._start()

    def _start(self) -> subprocess.Popen:
        proc = subprocess.Popen([str(self.exe), "--port", str(self.port), "--tick-ms", f"{self.tick_ms:g}"],
                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        line = proc.stdout.readline().strip()  # "listening on HOST:PORT"
        assert line.startswith("listening on "), f"hil_robot_sim printed {line!r}"
        self.port = int(line.rsplit(":", 1)[1])
        return proc

    def restart(self, _message: str = "") -> None:
        self.stop()
        self.proc = self._start()

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture
def sim_factory(robot_sim):
    started: list[Sim] = []

    def make(tick_ms: float) -> Sim:
        started.append(Sim(robot_sim, tick_ms))
        return started[-1]

    yield make
    for s in started:
        s.stop()


def _failed(results: list[CheckResult]) -> set[str]:
    return {r.name for r in results if not r.passed}


@pytest.mark.parametrize("tick_ms", [1, 4, 10])
def test_the_c_driver_passes_every_check_at_its_tick(sim_factory, tick_ms):
    sim = sim_factory(tick_ms)
    results = check_driver(CheckerConfig(port=sim.port, restart_check=True, restart_wait_s=10),
                           restart_prompt=sim.restart)
    assert [r.name for r in results] == list(CHECK_NAMES)
    assert not _failed(results), "\n".join(r.line() for r in results if not r.passed)


class Emulator(Sim):
    """``python -m cosim emulate`` (version 3) as a child process. At a 10 ms tick the CLI steps the
    plant FMU; the same emulator with the plant model it wraps (as the CLI runs it at any other
    tick) keeps the test free of a built FMU."""

    _AT_10_MS = ("import sys, signal, threading; from cosim.hil.emulator import EmulatorConfig, ModelPlant, "
                 "RobotEmulator; stop = threading.Event(); signal.signal(signal.SIGTERM, lambda *a: stop.set()); "
                 "emu = RobotEmulator(EmulatorConfig(port=int(sys.argv[1]), tick_ms=10.0), ModelPlant(step_s=0.01)); "
                 "emu.bind(); print('emulator listening on %s:%d' % emu.address, flush=True); emu.serve(stop.is_set)")

    def _start(self) -> subprocess.Popen:
        if self.tick_ms == 10:
            cmd = [sys.executable, "-c", self._AT_10_MS, str(self.port)]
        else:
            cmd = [sys.executable, "-m", "cosim", "emulate", "--port", str(self.port), "--tick-ms", f"{self.tick_ms:g}"]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=REPO,
                                env={**os.environ, "PYTHONPATH": str(REPO)})
        line = proc.stdout.readline().strip()
        assert line.startswith("emulator listening on "), f"the emulator printed {line!r}"
        self.port = int(line.rsplit(":", 1)[1])
        return proc


@pytest.mark.parametrize("tick_ms", [4, 8, 10])
def test_the_v3_emulator_passes_every_check(tick_ms):
    emu = Emulator(Path(sys.executable), tick_ms)
    try:
        results = check_driver(CheckerConfig(port=emu.port, restart_check=tick_ms == 4, restart_wait_s=20),
                               restart_prompt=emu.restart)
    finally:
        emu.stop()
    assert len(results) == len(CHECK_NAMES) - (tick_ms != 4)
    assert not _failed(results), "\n".join(r.line() for r in results if not r.passed)


class Relay:
    """A UDP relay between the checker and a driver that breaks one obligation: ``to_driver`` and
    ``from_driver`` get each datagram and return the datagrams to pass on (none: dropped). Without
    a key (loopback) it can derive the session keys from the HELLOs and WELCOMEs it sees, and so
    rewrite a STATE and tag it again, as a driver with that defect would have sent it."""

    def __init__(self, driver_port: int, *, to_driver=None, from_driver=None) -> None:
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", 0))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind(("127.0.0.1", 0))
        self.driver = ("127.0.0.1", driver_port)
        self.to_driver = to_driver or (lambda d: [d])
        self.from_driver = from_driver or (lambda d: [d])
        self.checker: tuple[str, int] | None = None
        self.nonces: dict[int, bytes] = {}
        self.session_keys: dict[int, bytes] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return self.front.getsockname()[1]

    def learn(self, data: bytes) -> None:
        """Session keys (empty psk, v3) from the HELLOs and WELCOMEs passing through."""
        if len(data) < HEADER.size or data[4] != 3:
            return
        session = int.from_bytes(data[8:12], "little")
        if data[5] == Kind.HELLO:
            self.nonces[session] = data[108:124]
        elif data[5] == Kind.WELCOME and session in self.nonces:
            self.session_keys[session] = keys.session_key(keys.NO_KEY, session, self.nonces[session], data[40:56],
                                                          version=3)

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.front, self.back], [], [], 0.05)
            for sock in ready:
                data, address = sock.recvfrom(4096)
                self.learn(data)
                if sock is self.front:
                    self.checker = address
                    for d in self.to_driver(data):
                        self.back.sendto(d, self.driver)
                elif self.checker is not None:
                    for d in self.from_driver(data):
                        self.front.sendto(d, self.checker)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.front.close()
        self.back.close()


def _kind(data: bytes) -> int:
    return data[5] if len(data) > 5 else -1


#: Offset of the STATE's missed_commands field (after v2's payload and sample_lag_ns).
_MISSED_COMMANDS_AT = HEADER.size + PAYLOAD_FORMATS[Kind.STATE].size + 4


def _breakages(relay_ref: list) -> dict:
    def zero_missed_commands(data: bytes) -> list[bytes]:
        relay = relay_ref[0]
        session = int.from_bytes(data[8:12], "little")
        if _kind(data) != Kind.STATE or session not in relay.session_keys:
            return [data]
        body = bytearray(data[:-16])
        body[_MISSED_COMMANDS_AT:_MISSED_COMMANDS_AT + 4] = bytes(4)
        return [bytes(body) + keys.tag(relay.session_keys[session], bytes(body))]

    opened: set[int] = set()

    def state_on_welcome(data: bytes) -> list[bytes]:  # a driver that opens the session on HELLO (as v2 did)
        relay = relay_ref[0]
        session = int.from_bytes(data[8:12], "little")
        if _kind(data) != Kind.WELCOME or session not in relay.session_keys or session in opened:
            return [data]
        opened.add(session)
        state = P.State(cmd_seq=0, cmd_stamp_ns=0, tick=0, t_s=0.0, theta_rad=(0.0,) * 5, theta_dot_rad_s=(0.0,) * 5,
                        tau_mnm=(0.0,) * 6, q_rad=(0.0,) * 8, tip_m=(0.0,) * 3, rejected=0, clamped=0)
        header = P.Header(kind=Kind.STATE, session=session, seq=1000, stamp_ns=1, version=3)
        return [data, P.encode(header, state, relay.session_keys[session])]

    return {
        "no_state_before_command": dict(from_driver=state_on_welcome),
        "bye": dict(to_driver=lambda d: [] if _kind(d) == Kind.BYE else [d]),            # BYE ignored
        "restart_notice": dict(from_driver=lambda d: [] if _kind(d) == Kind.RESTART else [d]),  # never says so
        "missed_commands": dict(from_driver=zero_missed_commands),                       # does not count them
    }


@pytest.mark.parametrize("broken", ["no_state_before_command", "bye", "restart_notice", "missed_commands"])
def test_a_driver_that_breaks_one_obligation_fails_that_check(sim_factory, broken):
    sim = sim_factory(10)
    ref: list = []
    relay = Relay(sim.port, **_breakages(ref)[broken])
    ref.append(relay)
    try:
        lines: list[str] = []
        results = check_driver(CheckerConfig(port=relay.port), report=lambda r: lines.append(r.line()))
    finally:
        relay.close()
    by_name = {r.name: r for r in results}
    assert not by_name[broken].passed, by_name[broken].line()
    assert by_name["welcome"].passed and by_name["first_state"].passed  # the relay itself passes the rest through
    assert any(line.startswith(f"FAIL {broken}: expected ") and ", got " in line for line in lines)
    assert "restart" not in by_name  # only with restart_check


def test_the_command_line_prints_one_line_per_check_and_writes_json(sim_factory, tmp_path, capsys):
    sim = sim_factory(10)
    out = tmp_path / "check.json"
    code = main(["hil-check", "--port", str(sim.port), "--json", str(out)])
    printed = capsys.readouterr().out.splitlines()
    doc = json.loads(out.read_text())
    assert code == 0, "\n".join(printed)
    assert [d["name"] for d in doc] == [n for n in CHECK_NAMES if n != "restart"]
    assert all(d["passed"] for d in doc)
    assert printed[:len(doc)] == [f"PASS {d['name']}" for d in doc]
    assert printed[-1] == f"hil-check: {len(doc)} of {len(doc)} checks passed"


def test_with_a_key_the_checks_pass_and_another_key_gets_no_welcome(robot_sim, tmp_path, capsys):
    key_file = keys.write_key_file(tmp_path / "hil.key")
    other = keys.write_key_file(tmp_path / "other.key")
    proc = subprocess.Popen([str(robot_sim), "--port", "0", "--key-file", str(key_file)], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    try:
        port = int(proc.stdout.readline().strip().rsplit(":", 1)[1])
        results = check_driver(CheckerConfig(port=port, psk=keys.load_key(key_file)))
        assert all(r.passed for r in results), "\n".join(r.line() for r in results if not r.passed)
        code = main(["hil-check", "--port", str(port), "--key-file", str(other), "--timeout", "0.3"])
        first = capsys.readouterr().out.splitlines()[0]
    finally:
        proc.terminate()
        proc.wait(timeout=5)
    assert code == 1 and first.startswith("FAIL welcome: ") and "a driver with another key answers nothing" in first


def test_no_driver_fails_the_handshake_and_marks_the_rest_not_run(capsys):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # a port nobody answers on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        code = main(["hil-check", "--port", str(port), "--timeout", "0.3"])
    printed = capsys.readouterr().out.splitlines()
    assert code == 1
    assert printed[0].startswith("FAIL welcome: expected a v3 WELCOME") and "got no WELCOME" in printed[0]
    assert printed[1] == "FAIL tick_range: expected the check to run, got not run: no session"


def test_a_bad_option_is_a_configuration_error(capsys):
    assert main(["hil-check", "--port", "0"]) == 2
    assert "hil-check: port: expected an integer 1..65535, got 0" in capsys.readouterr().err
    assert main(["hil-check", "--port", "47810", "--timeout", "0"]) == 2
    assert "timeout_s: expected 0.1..3600 s, got 0.0" in capsys.readouterr().err


def test_without_a_key_a_remote_driver_is_refused():
    with pytest.raises(HilConfigError, match="not loopback-only"):
        check_driver(CheckerConfig(host="192.0.2.1", port=47810))


def test_the_test_motion_stays_inside_its_bounds_and_is_constant_acceleration():
    start = (0.1, 3.6, -0.2, 40.5, 0.0)
    motion = swing(start, (1, -1, 1, -1, 1), 200)
    T = 0.01
    for (th0, v0), (th1, v1) in zip(motion, motion[1:]):
        for m in range(5):
            a = (v1[m] - v0[m]) / T
            assert abs(th1[m] - (th0[m] + v0[m] * T + 0.5 * a * T * T)) < 1e-12  # one acceleration per segment
            assert abs(a) <= 4.0 + 1e-9 and abs(v1[m]) <= MAX_SPEED_RAD_S
    for th, v in motion:  # every point, and braking to rest from it, within the excursion
        rest_th, rest_v = th, v
        for _ in range(200):
            rest_th, rest_v = brake_step(rest_th, rest_v, BRAKE_DECEL_RAD_S2, T)
        for m in range(5):
            assert abs(th[m] - start[m]) <= MAX_EXCURSION_RAD and abs(rest_th[m] - start[m]) <= MAX_EXCURSION_RAD
    assert max(th[0] for th, _ in motion) - start[0] > 0.02  # it does move (a check that could pass standing still)
    assert min(th[1] for th, _ in motion) - start[1] < -0.02  # direction -1 moves down


def test_a_motion_that_would_leave_the_bounds_is_refused_before_anything_is_sent():
    with pytest.raises(ConformanceError, match=r"motor R would reach .* expected within ±0.05 rad of 0.0000"):
        swing((0.03, 0, 0, 0, 0), (1,) * 5, 40, origin_rad=(0.0,) * 5)


def test_a_result_line_says_what_was_expected_and_what_was_seen():
    assert CheckResult("bye", True, "x", "y").line() == "PASS bye"
    assert CheckResult("bye", False, "no STATE after BYE", "3 STATEs").line() == \
        "FAIL bye: expected no STATE after BYE, got 3 STATEs"

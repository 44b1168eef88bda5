"""The adapter's UDP client and the emulator's robot side, on loopback, with a tiny stand-in plant.

Everything binds port 0 on 127.0.0.1 and reads the port back; every wait is bounded.
"""

from __future__ import annotations

import math
import socket
import threading
import time

import pytest

from cosim import hil_protocol as P
from cosim.emulator import EmulatorConfig, EmulatorConfigError, FaultConfig, PlantReading, RobotEmulator
from cosim.hil_link import HilLink, LinkConfig, LinkConfigError, LinkError, LinkStatus

DT = 0.01
THETA0 = (0.0, 3.6, 0.0, 40.5, 0.0)
HELLO = P.Hello(step_s=DT, noise_seed=0, tau_noise_scale=1.0, friction_scale=1.0, backlash_scale=1.0,
                stiffness_scale=1.0, theta0_rad=THETA0)


class ServoStub:
    """A first-order position servo (half the remaining error per step); records what it is sent."""

    def __init__(self) -> None:
        self.theta = list(THETA0)
        self.sent: list[tuple[tuple[float, ...], tuple[float, ...]]] = []

    def _reading(self, velocity) -> PlantReading:
        return PlantReading(theta_rad=tuple(self.theta), theta_dot_rad_s=tuple(velocity), tau_mnm=(0.0,) * 6,
                            q_rad=(0.0,) * 8, tip_m=(0.0,) * 3, truth=False)

    def start(self, hello: P.Hello) -> PlantReading:
        self.theta = list(hello.theta0_rad)
        self.sent.clear()
        return self._reading((0.0,) * 5)

    def step(self, cmd, vel) -> PlantReading:
        self.sent.append((tuple(cmd), tuple(vel)))
        new = [t + 0.5 * (c - t) for t, c in zip(self.theta, cmd)]
        velocity = [(n - t) / DT for n, t in zip(new, self.theta)]
        self.theta = new
        return self._reading(velocity)

    def close(self) -> None:
        pass


class RunningEmulator:
    """A RobotEmulator on a free loopback port, served from a thread until the context ends."""

    def __init__(self, faults: FaultConfig = FaultConfig(), hold_after_s: float = 0.1) -> None:
        self.plant = ServoStub()
        self.emulator = RobotEmulator(EmulatorConfig(port=0, faults=faults, hold_after_s=hold_after_s), self.plant)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self.emulator.serve, args=(self._stop.is_set,), daemon=True)

    def __enter__(self) -> "RunningEmulator":
        self.port = self.emulator.bind()[1]
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.emulator.close()
        assert not self._thread.is_alive()


def _config(port: int, **kw) -> LinkConfig:
    return LinkConfig(port=port, **{"connect_timeout_s": 1.0, **kw})


def _paced(link: HilLink, n: int, cmd=lambda k: THETA0, start: int = 0) -> list:
    t0, out = time.monotonic(), []
    for k in range(start, start + n):
        remaining = t0 + (k - start) * DT - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)  # real-time pacing, as the master does
        out.append(link.exchange(k, k * DT, cmd(k), (0.0,) * 5))
    return out


def test_session_opens_and_states_follow_the_commands():
    with RunningEmulator() as emu:
        link = HilLink(_config(emu.port))
        first = link.open(HELLO)
        assert first.theta_rad == THETA0 and first.tick == 0 and link.status == LinkStatus.FRESH
        target = tuple(t + 1.0 for t in THETA0)
        samples = _paced(link, 40, cmd=lambda k: target)
        link.close()
    fresh = [s for s in samples if s.status == LinkStatus.FRESH]
    assert len(fresh) >= 30  # no faults: nearly every step brings a new state
    assert all(s.status != LinkStatus.TRIPPED for s in samples)
    assert samples[-1].state.theta_rad == pytest.approx(target, abs=1e-6)  # the servo converged on the command
    assert 0.0 < samples[-1].rtt_ms < 50.0
    assert samples[-1].truth_valid is False  # the stub sends no truth: TRUTH_VALID is clear
    assert emu.emulator.counters["sessions"] == 1 and emu.emulator.counters["commands_applied"] >= 30
    assert link.dropped == 0 and link.status == LinkStatus.CLOSED


def test_no_robot_fails_the_handshake_within_the_connect_timeout():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))  # a port nobody answers on
    port = sock.getsockname()[1]
    link = HilLink(_config(port, connect_timeout_s=0.3))
    started = time.monotonic()
    with pytest.raises(LinkError, match=rf"no STATE from the robot at 127.0.0.1:{port} within 0.3 s"):
        link.open(HELLO)
    assert time.monotonic() - started < 0.6
    assert len(_drain(sock)) >= 3  # HELLO resent every 0.1 s
    sock.close()


def _drain(sock: socket.socket) -> list[bytes]:
    sock.setblocking(False)
    out = []
    while True:
        try:
            out.append(sock.recv(4096))
        except BlockingIOError:
            return out


class ManualRobot:
    """A robot socket the test drives by hand; answers the first HELLO with a state (seq 1)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.session = 0
        self.peer = None
        self._answer = threading.Thread(target=self._answer_hello, daemon=True)
        self._answer.start()

    def _answer_hello(self) -> None:
        self.sock.settimeout(2.0)
        data, self.peer = self.sock.recvfrom(4096)
        self.session = P.decode(data).header.session
        self.send_state(seq=1, theta=THETA0)

    def wait(self) -> None:
        self._answer.join(timeout=3.0)

    def state(self, seq: int, theta, session: int | None = None, flags=P.Flag.TRUTH_VALID) -> bytes:
        payload = P.State(cmd_seq=0, cmd_stamp_ns=0, tick=seq, t_s=seq * DT, theta_rad=tuple(theta),
                          theta_dot_rad_s=(0.0,) * 5, tau_mnm=(0.0,) * 6, q_rad=(0.0,) * 8, tip_m=(0.0,) * 3,
                          rejected=0, clamped=0)
        header = P.Header(kind=P.Kind.STATE, session=self.session if session is None else session, seq=seq,
                          stamp_ns=time.monotonic_ns(), flags=flags)
        return P.encode(header, payload)

    def send_state(self, seq: int, theta, **kw) -> None:
        self.sock.sendto(self.state(seq, theta, **kw), self.peer)


def test_foreign_malformed_duplicate_and_late_datagrams_are_dropped_and_counted():
    robot = ManualRobot()
    link = HilLink(_config(robot.port, reply_timeout_s=0.02, watchdog_timeout_s=5.0))
    link.open(HELLO)
    robot.wait()
    good = robot.state(5, (1.0,) * 5)
    rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rogue.bind(("127.0.0.1", 0))
    rogue.sendto(good, link.local_address)                                    # right bytes, foreign address
    robot.send_state(6, (2.0,) * 5, session=robot.session ^ 1)                # another session
    robot.sock.sendto(good[:-9], link.local_address)                         # truncated
    robot.sock.sendto(good[:4] + b"\x07" + good[5:], link.local_address)     # another version
    robot.sock.sendto(good[:-1] + bytes([good[-1] ^ 1]), link.local_address)  # bad checksum
    robot.sock.sendto(bytes(range(200)), link.local_address)                 # noise
    sample = link.exchange(0, 0.0, THETA0, (0.0,) * 5)
    assert sample.status == LinkStatus.STALE and sample.state.theta_rad == THETA0  # nothing usable: held
    robot.sock.sendto(good, link.local_address)
    robot.sock.sendto(good, link.local_address)                              # duplicate
    robot.send_state(3, (9.0,) * 5)                                           # older than 5: late
    sample = link.exchange(1, DT, THETA0, (0.0,) * 5)
    assert sample.status == LinkStatus.FRESH and sample.state.theta_rad == (1.0,) * 5 and sample.truth_valid
    assert link.exchange(2, 2 * DT, THETA0, (0.0,) * 5).state.theta_rad == (1.0,) * 5
    counts = {r.value: link.counters[r.value] for r in P.DropReason if link.counters[r.value]}
    assert counts == {"foreign_address": 1, "wrong_session": 1, "truncated": 1, "bad_version": 1, "bad_checksum": 1,
                      "bad_magic": 1, "duplicate": 1, "late": 1}
    assert link.dropped == 8 and link.stale_samples == 2
    link.close()
    rogue.close()
    robot.sock.close()


def test_the_watchdog_trips_latches_and_says_bye():
    robot = ManualRobot()
    link = HilLink(_config(robot.port, reply_timeout_s=0.005, watchdog_timeout_s=0.05))
    link.open(HELLO)
    robot.wait()
    opened = time.monotonic()
    statuses = []
    while time.monotonic() - opened < 1.0 and (not statuses or statuses[-1] != LinkStatus.TRIPPED):
        statuses.append(link.exchange(len(statuses), len(statuses) * DT, THETA0, (0.0,) * 5).status)
    tripped_after = time.monotonic() - opened
    assert statuses[-1] == LinkStatus.TRIPPED and set(statuses[:-1]) == {LinkStatus.STALE}
    assert 0.05 <= tripped_after < 0.05 + 0.005 + 0.02  # watchdog + one reply wait + scheduling margin
    robot.send_state(2, (1.0,) * 5)  # a late answer does not un-trip the link
    assert link.exchange(99, 0.99, THETA0, (0.0,) * 5).status == LinkStatus.TRIPPED
    kinds = [P.decode(d).header.kind for d in _drain(robot.sock)]
    assert P.Kind.BYE in kinds and kinds[-1] == P.Kind.BYE  # nothing sent after the trip but BYE
    link.close()
    robot.sock.close()


def test_twenty_percent_loss_with_duplicates_reordering_and_delay_keeps_the_link_up():
    faults = FaultConfig(loss=0.2, duplicate=0.2, reorder=0.2, delay_s=0.02, seed=3)
    with RunningEmulator(faults=faults) as emu:
        link = HilLink(_config(emu.port, watchdog_timeout_s=0.2))
        link.open(HELLO)
        samples = _paced(link, 100, cmd=lambda k: tuple(t + 0.01 * k for t in THETA0))
        link.close()
    statuses = [s.status for s in samples]
    assert LinkStatus.TRIPPED not in statuses
    assert 5 <= link.stale_samples == statuses.count(LinkStatus.STALE) <= 60
    assert link.counters["duplicate"] > 0 and link.counters["late"] > 0
    ticks = [s.state.tick for s in samples]
    assert ticks == sorted(ticks)  # what the controller sees never goes back in time
    assert samples[-1].rtt_ms > 40.0  # two 20 ms legs
    lost = emu.emulator.inbound.counts["lost"] + emu.emulator.outbound.counts["lost"]
    assert lost > 0 and emu.emulator.counters["duplicate"] + emu.emulator.counters["late"] > 0


def test_the_robot_holds_its_last_command_with_zero_velocity_when_commands_stop():
    with RunningEmulator() as emu:
        link = HilLink(_config(emu.port))
        link.open(HELLO)
        target = tuple(t + 0.5 for t in THETA0)
        for k in range(5):
            link._send(P.Kind.COMMAND, P.Command(step=k, t_s=k * DT, theta_cmd_rad=target,
                                                 theta_dot_cmd_rad_s=(3.0,) * 5))
            time.sleep(DT)
        time.sleep(0.2)  # no commands: the robot holds, then flags HOLDING
        sample = link.exchange(9, 0.09, target, (0.0,) * 5)
        link.close()
    sent = emu.plant.sent
    assert (target, (3.0,) * 5) in sent
    assert sent[-2] == (target, (0.0,) * 5)  # after the commands: the last position, no feed-forward
    assert sample.state.theta_rad == pytest.approx(target, abs=1e-6)
    assert emu.emulator.counters["missed_commands"] >= 10


def test_a_second_session_restarts_the_plant_and_the_old_one_is_ignored():
    with RunningEmulator() as emu:
        first = HilLink(_config(emu.port), session=11)
        first.open(HELLO)
        second = HilLink(_config(emu.port), session=22)
        state = second.open(P.Hello(**{**HELLO.__dict__, "theta0_rad": (1.0,) * 5}))
        assert state.theta_rad == (1.0,) * 5
        first._send(P.Kind.COMMAND, P.Command(step=0, t_s=0.0, theta_cmd_rad=(5.0,) * 5,
                                              theta_dot_cmd_rad_s=(0.0,) * 5))
        samples = _paced(second, 10, cmd=lambda k: (1.0,) * 5)
        first.close()
        second.close()
    assert samples[-1].state.theta_rad == pytest.approx((1.0,) * 5)  # the old session's command was not applied
    assert emu.emulator.counters["foreign_address"] >= 1 and emu.emulator.counters["sessions"] == 2


@pytest.mark.parametrize("kwargs, needle", [
    ({"port": 0}, "port: expected an integer 1..65535, got 0"),
    ({"port": 5, "host": ""}, "host: expected"),
    ({"port": 5, "reply_timeout_s": -1.0}, "reply_timeout_s: expected a positive number of seconds, got -1.0"),
    ({"port": 5, "watchdog_timeout_s": 0.001}, "watchdog_timeout_s: expected more than reply_timeout_s"),
    ({"port": 5, "connect_timeout_s": math.nan}, "connect_timeout_s"),
])
def test_link_config_names_the_bad_field(kwargs, needle):
    with pytest.raises(LinkConfigError, match=needle):
        LinkConfig(**kwargs)


@pytest.mark.parametrize("kwargs, needle", [
    ({"loss": 1.5}, "loss: expected a fraction in \\[0, 1\\], got 1.5"),
    ({"delay_s": -0.01}, "delay_s: expected 0..10 s"),
    ({"seed": 1.5}, "seed: expected an integer"),
])
def test_fault_config_names_the_bad_field(kwargs, needle):
    with pytest.raises(EmulatorConfigError, match=needle):
        FaultConfig(**kwargs)

"""The adapter's UDP client and the emulator's robot side, on loopback, with a tiny stand-in plant.

Everything binds port 0 on 127.0.0.1 and reads the port back; every wait is bounded.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time

import pytest

from plant_models.contract import PLAN_POINTS

from cosim.hil import keys
from cosim.hil import protocol as P
from cosim.hil.emulator import EmulatorConfig, EmulatorConfigError, FaultConfig, PlantReading, RobotEmulator
from cosim.hil.errors import HilConfigError
from cosim.hil.link import HilLink, LinkConfig, LinkConfigError, LinkError, LinkStatus

DT = 0.01
THETA0 = (0.0, 3.6, 0.0, 40.5, 0.0)
HELLO = P.Hello(step_s=DT, noise_seed=0, tau_noise_scale=1.0, friction_scale=1.0, backlash_scale=1.0,
                stiffness_scale=1.0, theta0_rad=THETA0, nonce=bytes(16))
PSK = bytes(range(1, 33))
ZEROS = (0.0,) * 5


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

    def __init__(self, faults: FaultConfig = FaultConfig(), hold_after_s: float = 0.1, psk: bytes | None = PSK,
                 **kw) -> None:
        self.plant = ServoStub()
        kw.setdefault("protocol", 2)  # the link speaks version 2
        self.emulator = RobotEmulator(EmulatorConfig(port=0, faults=faults, hold_after_s=hold_after_s, psk=psk, **kw),
                                      self.plant)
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
    return LinkConfig(port=port, **{"connect_timeout_s": 1.0, "psk": PSK, **kw})


def _plan(theta, vel=ZEROS, n: int = 1):
    return [(tuple(theta), tuple(vel))] * n


def _paced(link: HilLink, n: int, cmd=lambda k: THETA0, start: int = 0, points: int = 1) -> list:
    t0, out = time.monotonic(), []
    for k in range(start, start + n):
        remaining = t0 + (k - start) * DT - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)  # real-time pacing, as the master does
        out.append(link.exchange(k, k * DT, _plan(cmd(k), n=points)))
    return out


def test_session_opens_and_states_follow_the_commands():
    with RunningEmulator() as emu:
        link = HilLink(_config(emu.port))
        first = link.open(HELLO)
        assert first.theta_rad == THETA0 and first.tick == 0 and link.status == LinkStatus.FRESH
        assert (first.applied_step, first.applied_point) == (-1, 0)  # nothing applied yet
        target = tuple(t + 1.0 for t in THETA0)
        samples = _paced(link, 40, cmd=lambda k: target)
        link.close()
    fresh = [s for s in samples if s.status == LinkStatus.FRESH]
    assert len(fresh) >= 30  # no faults: nearly every step brings a new state
    assert all(s.status != LinkStatus.TRIPPED for s in samples)
    assert samples[-1].state.theta_rad == pytest.approx(target, abs=1e-6)  # the servo converged on the command
    assert 0.0 < samples[-1].rtt_ms < 50.0
    assert samples[-1].truth_valid is False  # the stub sends no truth: TRUTH_VALID is clear
    steps = [s.state.applied_step for s in fresh]
    assert steps == sorted(steps) and 30 <= steps[-1] <= 39  # the echo names the commands applied
    assert emu.emulator.counters["sessions"] == 1 and emu.emulator.counters["commands_applied"] >= 30
    assert link.dropped == 0 and link.status == LinkStatus.CLOSED and emu.emulator.auth_dropped == 0


def test_no_robot_fails_the_handshake_within_the_connect_timeout():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))  # a port nobody answers on
    port = sock.getsockname()[1]
    link = HilLink(_config(port, connect_timeout_s=0.3))
    started = time.monotonic()
    with pytest.raises(LinkError, match=rf"no STATE from the robot at 127.0.0.1:{port} within 0.3 s"):
        link.open(HELLO)
    assert time.monotonic() - started < 0.6
    hellos = [P.decode(d, lambda h: keys.hello_key(PSK, h.version), versions=(2, 3)) for d in _drain(sock)]
    by_version = {v: [h for h in hellos if h.header.version == v] for v in (2, 3)}
    # protocol 0 (auto): a v3 and a v2 HELLO at every round, each resent every 0.1 s with one nonce and session
    for version, sent in by_version.items():
        assert len(sent) >= 3 and len({h.payload.nonce for h in sent}) == 1, version
        assert len({h.header.session for h in sent}) == 1 and [h.header.seq for h in sent] == list(
            range(1, len(sent) + 1))  # every datagram a new seq
        assert sent[0].payload.nonce != bytes(16)  # the link's own fresh nonce, not the placeholder
    assert by_version[2][0].payload.nonce != by_version[3][0].payload.nonce
    assert by_version[2][0].header.session != by_version[3][0].header.session
    assert hellos[0].header.version == 3  # v3 first in each round
    sock.close()


def test_a_robot_with_another_key_never_opens_a_session():
    with RunningEmulator(psk=bytes(32)) as emu:
        link = HilLink(_config(emu.port, connect_timeout_s=0.3))
        with pytest.raises(LinkError, match="same key file"):
            link.open(HELLO)
    assert emu.emulator.counters["bad_tag"] >= 3 and emu.emulator.auth_dropped >= 3
    assert emu.emulator.counters["sessions"] == 0


def _drain(sock: socket.socket) -> list[bytes]:
    sock.setblocking(False)
    out = []
    while True:
        try:
            out.append(sock.recv(4096))
        except BlockingIOError:
            return out


class ManualRobot:
    """A robot socket the test drives by hand: answers the first HELLO with WELCOME and a state (seq 1, 2)."""

    def __init__(self, psk: bytes = PSK) -> None:
        self.psk = psk
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.session = 0
        self.peer = None
        self.key = b""
        self.hello_datagram = b""
        self._answer = threading.Thread(target=self._answer_hello, daemon=True)
        self._answer.start()

    def _answer_hello(self) -> None:
        self.sock.settimeout(2.0)
        while True:  # a v2 driver: the adapter's v3 HELLO (protocol 0) is dropped, as its version is not 2
            self.hello_datagram, self.peer = self.sock.recvfrom(4096)
            if self.hello_datagram[4] == P.VERSION:
                break
        hello = P.decode(self.hello_datagram, lambda h: keys.hello_key(self.psk))
        self.session = hello.header.session
        nonce_r = bytes(range(50, 66))
        self.key = keys.session_key(self.psk, self.session, hello.payload.nonce, nonce_r)
        welcome = P.encode(P.Header(kind=P.Kind.WELCOME, session=self.session, seq=1, stamp_ns=1),
                           P.Welcome(nonce_a=hello.payload.nonce, nonce_r=nonce_r), keys.hello_key(self.psk))
        self.sock.sendto(welcome, self.peer)
        self.send_state(seq=2, theta=THETA0)

    def wait(self) -> None:
        self._answer.join(timeout=3.0)

    def state(self, seq: int, theta, session: int | None = None, flags=P.Flag.TRUTH_VALID, key=None,
              version: int = P.VERSION, applied=(-1, 0)) -> bytes:
        payload = P.State(cmd_seq=0, cmd_stamp_ns=0, tick=seq, t_s=seq * DT, theta_rad=tuple(theta),
                          theta_dot_rad_s=(0.0,) * 5, tau_mnm=(0.0,) * 6, q_rad=(0.0,) * 8, tip_m=(0.0,) * 3,
                          rejected=0, clamped=0, applied_step=applied[0], applied_point=applied[1])
        header = P.Header(kind=P.Kind.STATE, session=self.session if session is None else session, seq=seq,
                          stamp_ns=time.monotonic_ns(), flags=flags, version=version)
        return P.encode(header, payload, self.key if key is None else key)

    def send_state(self, seq: int, theta, **kw) -> None:
        self.sock.sendto(self.state(seq, theta, **kw), self.peer)

    def commands(self) -> list[P.Message]:
        return [P.decode(d, lambda h: self.key) for d in _drain(self.sock) if d[5] == P.Kind.COMMAND]


def _opened(robot: ManualRobot, **kw) -> HilLink:
    link = HilLink(_config(robot.port, **{"reply_timeout_s": 0.02, "watchdog_timeout_s": 5.0, **kw}))
    link.open(HELLO)
    robot.wait()
    return link


def test_forged_replayed_malformed_duplicate_and_late_datagrams_are_dropped_and_counted(caplog):
    robot = ManualRobot()
    link = _opened(robot)
    good = robot.state(5, (1.0,) * 5)
    rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rogue.bind(("127.0.0.1", 0))
    robot.send_state(6, (2.0,) * 5, session=robot.session ^ 1)                 # another session: no key for it
    robot.sock.sendto(good[:-9], link.local_address)                           # truncated
    robot.sock.sendto(good[:4] + b"\x07" + good[5:], link.local_address)      # another version
    robot.sock.sendto(good[:-1] + bytes([good[-1] ^ 1]), link.local_address)  # forged: tag off by one bit
    robot.sock.sendto(good[:100] + bytes([good[100] ^ 4]) + good[101:], link.local_address)  # forged payload
    robot.send_state(7, (3.0,) * 5, key=bytes(32))                              # another key
    robot.sock.sendto(bytes(range(200)), link.local_address)                  # noise
    with caplog.at_level(logging.ERROR, logger="cosim.hil.link"):
        for _ in range(3):
            robot.send_state(8, (4.0,) * 5, version=1)                          # a version-1 robot
        sample = link.exchange(0, 0.0, _plan(THETA0))
    assert sample.status == LinkStatus.STALE and sample.state.theta_rad == THETA0  # nothing usable: held
    v1_lines = [r.getMessage() for r in caplog.records if "v1" in r.getMessage()]
    assert v1_lines == [f"peer at 127.0.0.1:{robot.port} speaks HIL protocol v1; this side speaks v2 "
                        f"(authenticated plan streaming): update the robot driver"]  # once, however many
    robot.sock.sendto(good, link.local_address)
    robot.sock.sendto(good, link.local_address)                                # duplicate (network)
    rogue.sendto(good, link.local_address)                                     # the same bytes from elsewhere
    robot.send_state(3, (9.0,) * 5)                                             # older than 5: late
    sample = link.exchange(1, DT, _plan(THETA0))
    assert sample.status == LinkStatus.FRESH and sample.state.theta_rad == (1.0,) * 5 and sample.truth_valid
    assert link.exchange(2, 2 * DT, _plan(THETA0)).state.theta_rad == (1.0,) * 5
    counts = {r.value: link.counters[r.value] for r in P.DropReason if link.counters[r.value]}
    assert counts == {"unknown_session": 1, "truncated": 1, "bad_version": 1, "bad_tag": 3, "bad_magic": 1,
                      "v1_datagram": 3, "duplicate": 1, "replayed": 1, "late": 1}
    assert link.auth_dropped == 1 + 3 + 1 + 3  # unknown session, three bad tags, the replay, three untagged v1
    assert link.dropped == 13 and link.stale_samples == 2
    published = link.link_counters()  # the adapter's link_counters output
    assert published["dropped"] == counts and published["auth_dropped"] == link.auth_dropped
    assert published["late_samples"] == 2  # the duplicate and the late state; the replay counts as auth
    assert (published["protocol"], published["tick_ms"], published["stale_samples"]) == (2, 10.0, 2)
    link.close()
    rogue.close()
    robot.sock.close()


def test_an_authentic_state_from_a_new_address_is_accepted_with_a_key_and_a_stale_step_keeps_its_echo():
    robot = ManualRobot()
    link = _opened(robot)
    moved = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    moved.bind(("127.0.0.1", 0))
    moved.sendto(robot.state(5, (1.0,) * 5, applied=(12, 3)), link.local_address)  # the tag authenticates
    sample = link.exchange(0, 0.0, _plan(THETA0))
    assert sample.state.theta_rad == (1.0,) * 5 and (sample.state.applied_step, sample.state.applied_point) == (12, 3)
    stale = link.exchange(1, DT, _plan(THETA0))  # nothing new: the held state keeps its echo
    assert stale.status == LinkStatus.STALE and (stale.state.applied_step, stale.state.applied_point) == (12, 3)
    link.close()
    moved.close()
    robot.sock.close()


def test_the_command_carries_the_plan_and_hold_sends_the_held_position():
    robot = ManualRobot()
    link = _opened(robot)
    points = [((1.0 + j,) * 5, (2.0 * j,) * 5) for j in range(PLAN_POINTS)]
    link.exchange(7, 0.07, points, 55.0)
    link.exchange(8, 0.08, None, 55.0, hold=True)
    first, held = robot.commands()
    last = PLAN_POINTS - 1
    assert first.payload.cmd_step == 7 and first.payload.brake_decel == 55.0 and len(first.payload.points) == PLAN_POINTS
    assert first.payload.points[last] == P.Point(theta_rad=(1.0 + last,) * 5, theta_dot_rad_s=(2.0 * last,) * 5)
    assert held.header.flags & P.Flag.HOLD and held.payload.points[0].theta_rad == THETA0
    with pytest.raises(ValueError, match=f"expected 1..{PLAN_POINTS} points, got {PLAN_POINTS + 1}"):
        link.exchange(9, 0.09, points + points[:1])
    link.close()
    robot.sock.close()


def test_the_watchdog_trips_latches_and_says_bye():
    robot = ManualRobot()
    link = _opened(robot, reply_timeout_s=0.005, watchdog_timeout_s=0.05)
    opened = time.monotonic()
    statuses = []
    while time.monotonic() - opened < 1.0 and (not statuses or statuses[-1] != LinkStatus.TRIPPED):
        statuses.append(link.exchange(len(statuses), len(statuses) * DT, _plan(THETA0)).status)
    tripped_after = time.monotonic() - opened
    assert statuses[-1] == LinkStatus.TRIPPED and set(statuses[:-1]) == {LinkStatus.STALE}
    assert 0.05 <= tripped_after < 0.05 + 0.005 + 0.05  # watchdog + one reply wait + scheduling margin
    robot.send_state(3, (1.0,) * 5)  # a late answer does not un-trip the link
    assert link.exchange(99, 0.99, _plan(THETA0)).status == LinkStatus.TRIPPED
    kinds = [P.decode(d, lambda h: robot.key).header.kind for d in _drain(robot.sock)]
    assert P.Kind.BYE in kinds and kinds[-1] == P.Kind.BYE  # nothing sent after the trip but BYE
    assert P.Kind.HELLO not in kinds and link.reconnecting_steps == 0  # v2: no resume, the v2 trip
    link.close()
    robot.sock.close()


def test_twenty_percent_loss_with_duplicates_reordering_delay_and_jitter_keeps_the_link_up():
    faults = FaultConfig(loss=0.2, duplicate=0.2, reorder=0.2, delay_s=0.02, jitter_s=0.003, seed=3)
    with RunningEmulator(faults=faults) as emu:
        link = HilLink(_config(emu.port, watchdog_timeout_s=0.2))
        link.open(HELLO)
        samples = _paced(link, 100, cmd=lambda k: tuple(t + 0.01 * k for t in THETA0), points=10)
        link.close()
    statuses = [s.status for s in samples]
    assert LinkStatus.TRIPPED not in statuses
    assert 5 <= link.stale_samples == statuses.count(LinkStatus.STALE) <= 60
    assert link.counters["duplicate"] > 0 and link.counters["late"] > 0
    assert link.auth_dropped == 0 and emu.emulator.auth_dropped == 0  # network faults are not attacks
    ticks = [s.state.tick for s in samples]
    assert ticks == sorted(ticks)  # what the controller sees never goes back in time
    assert samples[-1].rtt_ms > 35.0  # two 17..23 ms legs
    lost = emu.emulator.inbound.counts["lost"] + emu.emulator.outbound.counts["lost"]
    assert lost > 0 and emu.emulator.counters["duplicate"] + emu.emulator.counters["late"] > 0
    assert emu.emulator.counters["plan_points_followed"] > 0  # lost commands: the robot followed the plan


def test_the_robot_brakes_to_a_stop_when_commands_stop():
    with RunningEmulator() as emu:
        link = HilLink(_config(emu.port))
        link.open(HELLO)
        target = tuple(t + 0.5 for t in THETA0)
        for k in range(5):
            link.exchange(k, k * DT, _plan(target, (3.0,) * 5), 100.0)
            time.sleep(DT)
        time.sleep(0.2)  # no commands: one-point plans run out at once, the robot brakes, then HOLDING
        sample = link.exchange(9, 0.09, _plan(target), 100.0)
        link.close()
    sent = emu.plant.sent
    assert (target, (3.0,) * 5) in sent
    # 3 rad/s at 100 rad/s2: one tick to 2, then 1, then 0; from then on it stays put at zero velocity.
    i = max(k for k, s in enumerate(sent) if s == (target, (3.0,) * 5))
    velocities = [v[0] for _, v in sent[i:i + 6]]
    assert velocities == pytest.approx([3.0, 2.0, 1.0, 0.0, 0.0, 0.0])
    # theta' = theta + v dt + a dt^2 / 2 with a = -100: 0.025 + 0.015 + 0.005 rad, then it stays
    assert [c[0] - target[0] for c, _ in sent[i + 1:i + 6]] == pytest.approx([0.025, 0.04, 0.045, 0.045, 0.045])
    assert emu.emulator.counters["missed_commands"] >= 10 and emu.emulator.counters["braking_ticks"] >= 10
    assert sample.state.applied_point >= 10  # the echo says: braking past the plan's end


def test_a_second_session_restarts_the_plant_and_the_old_one_is_ignored():
    with RunningEmulator() as emu:
        first = HilLink(_config(emu.port), session=11)
        first.open(HELLO)
        second = HilLink(_config(emu.port), session=22)
        state = second.open(P.Hello(**{**HELLO.__dict__, "theta0_rad": (1.0,) * 5}))
        assert state.theta_rad == (1.0,) * 5
        first.exchange(0, 0.0, _plan((5.0,) * 5))
        samples = _paced(second, 10, cmd=lambda k: (1.0,) * 5)
        first.close()
        second.close()
    assert samples[-1].state.theta_rad == pytest.approx((1.0,) * 5)  # the old session's command was not applied
    assert emu.emulator.counters["unknown_session"] >= 1 and emu.emulator.counters["sessions"] == 2


def test_without_a_key_only_loopback_is_allowed_and_a_warning_says_so(caplog):
    with pytest.raises(LinkConfigError, match="not loopback-only.*hil-key"):
        HilLink(LinkConfig(host="192.0.2.1", port=5, psk=None)).open(HELLO)
    with pytest.raises(HilConfigError, match="emulator --key-file: no key file, but the link 0.0.0.0"):
        RobotEmulator(EmulatorConfig(host="0.0.0.0", port=0), ServoStub()).bind()
    with caplog.at_level(logging.WARNING), RunningEmulator(psk=None) as emu:
        link = HilLink(_config(emu.port, psk=None))
        link.open(HELLO)
        assert _paced(link, 5)[-1].status == LinkStatus.FRESH
        link.close()
    warnings = [r.getMessage() for r in caplog.records if "no key file" in r.getMessage()]
    assert len(warnings) == 2 and "loopback" in warnings[0]  # once per side


@pytest.mark.parametrize("kwargs, needle", [
    ({"port": 0}, "port: expected an integer 1..65535, got 0"),
    ({"port": 5, "host": ""}, "host: expected"),
    ({"port": 5, "reply_timeout_s": -1.0}, "reply_timeout_s: expected a positive number of seconds, got -1.0"),
    ({"port": 5, "watchdog_timeout_s": 0.001}, "watchdog_timeout_s: expected more than reply_timeout_s"),
    ({"port": 5, "connect_timeout_s": math.nan}, "connect_timeout_s"),
    ({"port": 5, "psk": b"short"}, "psk: expected at least 16 bytes"),
    ({"port": 5, "protocol": 4}, r"protocol: expected 0 \(auto\), 2 or 3, got 4"),
    ({"port": 5, "protocol": True}, r"protocol: expected 0 \(auto\), 2 or 3, got True"),
    ({"port": 5, "resume_after_s": 0.0}, "resume_after_s: expected a positive number of seconds, got 0.0"),
    ({"port": 5, "reconnect_timeout_s": math.inf}, "reconnect_timeout_s: expected a positive number of seconds, "
                                                   "got inf"),
])
def test_link_config_names_the_bad_field(kwargs, needle):
    with pytest.raises(LinkConfigError, match=needle):
        LinkConfig(**kwargs)


@pytest.mark.parametrize("kwargs, needle", [
    ({"loss": 1.5}, "loss: expected a fraction in \\[0, 1\\], got 1.5"),
    ({"burst_loss": -0.1}, "burst_loss: expected a fraction"),
    ({"burst_len": (5, 3)}, "burst_len: expected \\(MIN, MAX\\) integers with 1 <= MIN <= MAX, got \\(5, 3\\)"),
    ({"delay_s": -0.01}, "delay_s: expected 0..10 s"),
    ({"jitter_s": math.inf}, "jitter_s: expected 0..10 s"),
    ({"seed": 1.5}, "seed: expected an integer"),
])
def test_fault_config_names_the_bad_field(kwargs, needle):
    with pytest.raises(EmulatorConfigError, match=needle):
        FaultConfig(**kwargs)


@pytest.mark.parametrize("kwargs, needle", [
    ({"stall_motor": "W"}, "stall_motor, stall_at_s: expected both or neither"),
    ({"stall_motor": "X", "stall_at_s": 1.0}, "stall_motor: expected one of \\['R', 'e1', 'e2', 'W', 'j1'\\], got 'X'"),
    ({"stall_motor": "W", "stall_at_s": -1.0}, "stall_at_s: expected 0..1e\\+06 s, got -1.0"),
    ({"tap_port": 70000}, "tap_port: expected an integer 1..65535, got 70000"),
])
def test_emulator_config_names_the_bad_field(kwargs, needle):
    with pytest.raises(EmulatorConfigError, match=needle):
        EmulatorConfig(**kwargs)


# --- protocol v3, against a scripted v3 driver ----------------------------------------------------

class StubDriverV3:
    """A minimal v3 driver on a thread: WELCOME for a HELLO (pending session), the first COMMAND
    makes a session current, one STATE per COMMAND of it, RESTART for a COMMAND of a session it
    does not know. ``mute`` stops every answer (:meth:`stall` keeps what arrives meanwhile and
    :meth:`unstall` answers it all, in order: a driver that was only slow); :meth:`restart` forgets every session and draws a
    new boot id (a restarted process), :meth:`forget` forgets them keeping the boot id (another
    session took over). Records every datagram as (version, kind, session, flags, payload)."""

    def __init__(self, psk: bytes = PSK, tick_ns: int = 10_000_000, refuse: int = 0, lag_ns: int = 0,
                 theta_dot=(0.5,) * 5) -> None:
        self.psk, self.tick_ns, self.refuse, self.lag_ns, self.theta_dot = psk, tick_ns, refuse, lag_ns, theta_dot
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.005)
        self.port = self.sock.getsockname()[1]
        self.boot_id = bytes(range(8))
        self.lock = threading.Lock()
        self.mute = False
        self.backlog: list[tuple[bytes, tuple]] | None = None
        self.sessions: dict[int, bytes] = {}   # pending and current: id -> key
        self.current: int | None = None
        self.seq: dict[int, int] = {}
        self.restart_seq = 0
        self.received: list[tuple[int, P.Kind, int, P.Flag, object]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def stall(self) -> None:
        with self.lock:
            self.backlog = []

    def unstall(self) -> int:
        """Answer the backlog in order; how many datagrams it held."""
        with self.lock:
            backlog, self.backlog = self.backlog or [], None
            for data, peer in backlog:
                self._handle(data, peer)
        return len(backlog)

    def restart(self) -> None:
        with self.lock:
            self.sessions.clear()
            self.current = None
            self.boot_id = bytes(range(10, 18))

    def forget(self) -> None:
        with self.lock:
            self.sessions.clear()
            self.current = None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.sock.close()

    def of_kind(self, kind: P.Kind, version: int = 3) -> list:
        with self.lock:
            return [r for r in self.received if r[1] == kind and r[0] == version]

    def _key_for(self, header: P.Header) -> bytes | None:
        if header.kind == P.Kind.HELLO:
            return keys.hello_key(self.psk, 3)
        return self.sessions.get(header.session)

    def _send(self, peer, kind: P.Kind, session: int, payload, flags=P.Flag.NONE, key=None) -> None:
        if kind == P.Kind.RESTART:
            self.restart_seq += 1
            seq = self.restart_seq
        else:
            seq = self.seq[session] = self.seq.get(session, 0) + 1
        header = P.Header(kind=kind, session=session, seq=seq, stamp_ns=time.monotonic_ns(), flags=flags, version=3)
        self.sock.sendto(P.encode(header, payload, key if key is not None else self.sessions[session]), peer)

    def _state(self, peer, session: int, command: P.Message) -> None:
        h, c = command.header, command.payload
        state = P.State(cmd_seq=h.seq, cmd_stamp_ns=h.stamp_ns, tick=self.seq.get(session, 0), t_s=0.0,
                        theta_rad=THETA0, theta_dot_rad_s=self.theta_dot, tau_mnm=(0.0,) * 6, q_rad=(0.0,) * 8,
                        tip_m=(0.0,) * 3, rejected=0, clamped=0, applied_step=c.cmd_step, applied_point=0,
                        sample_lag_ns=self.lag_ns, missed_commands=2, interp_clamps=3, missed_ticks=4)
        self._send(peer, P.Kind.STATE, session, state)

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                data, peer = self.sock.recvfrom(4096)
            except socket.timeout:
                continue
            with self.lock:
                if self.backlog is not None:
                    self.backlog.append((data, peer))
                else:
                    self._handle(data, peer)

    def _handle(self, data: bytes, peer) -> None:
        """One datagram (the caller holds the lock)."""
        if data[4] != 3:
            self.received.append((data[4], P.Kind(data[5]), 0, P.Flag.NONE, None))
            return
        header = P.peek_header(data, versions=(3,))
        if header.kind in (P.Kind.COMMAND, P.Kind.BYE) and header.session not in self.sessions:
            self.received.append((3, header.kind, header.session, header.flags, None))
            if not self.mute:
                self._send(peer, P.Kind.RESTART, header.session,
                           P.Restart(boot_id=self.boot_id, seen_seq=header.seq), key=keys.hello_key(self.psk, 3))
            return
        message = P.decode(data, self._key_for, versions=(3,))
        self.received.append((3, header.kind, header.session, header.flags, message.payload))
        if self.mute:
            return
        if header.kind == P.Kind.HELLO:
            hello = message.payload
            nonce_r = bytes(16 - i for i in range(16))
            refused = self.refuse != 0
            if not refused:
                self.sessions[header.session] = keys.session_key(self.psk, header.session, hello.nonce,
                                                                 nonce_r, 3)
            welcome = P.Welcome(nonce_a=hello.nonce, nonce_r=nonce_r, tick_ns=self.tick_ns,
                                refuse_reason=self.refuse, boot_id=self.boot_id)
            self._send(peer, P.Kind.WELCOME, header.session, welcome,
                       flags=P.Flag.REFUSED if refused else P.Flag.NONE, key=keys.hello_key(self.psk, 3))
        elif header.kind == P.Kind.COMMAND:
            if header.session != self.current:  # the first COMMAND of a pending session: it is current now
                if self.current is not None:
                    self.sessions.pop(self.current, None)
                self.current = header.session
            self._state(peer, header.session, message)


def _eventually(check, timeout_s: float = 2.0):
    """``check()`` once it is truthy, polled every 5 ms for at most ``timeout_s``; else its last value."""
    deadline = time.monotonic() + timeout_s
    while not (value := check()) and time.monotonic() < deadline:
        time.sleep(0.005)
    return value


def _v3(stub: StubDriverV3, **kw) -> HilLink:
    return HilLink(_config(stub.port, **{"reply_timeout_s": 0.004, **kw}))


def test_v3_negotiated_in_auto_opens_on_a_first_command_that_holds():
    stub = StubDriverV3(tick_ns=4_000_000)
    link = _v3(stub)
    first = link.open(HELLO)
    assert link.protocol == 3 and link.tick_ms == 4.0 and link.status == LinkStatus.FRESH
    assert stub.of_kind(P.Kind.HELLO, version=2)  # auto: a v2 HELLO went too (a v3 driver drops it)
    (cmd_version, _, session, flags, command), = stub.of_kind(P.Kind.COMMAND)[:1]
    assert session == link.current_session and flags & P.Flag.HOLD  # the session opens on a HOLD
    assert command.cmd_step == 0 and command.points[0].theta_rad == (0.0,) * 5
    assert first.applied_step == 0 and first.missed_ticks == 4  # the stub's answer to that HOLD
    sample = link.exchange(1, DT, _plan(THETA0))
    counters = link.link_counters()
    assert sample.status == LinkStatus.FRESH and counters["protocol"] == 3 and counters["tick_ms"] == 4.0
    assert (counters["missed_commands"], counters["interp_clamps"], counters["missed_ticks"]) == (2, 3, 4)
    link.close()
    assert _eventually(lambda: stub.of_kind(P.Kind.BYE))  # the stub's thread reads it soon after
    stub.close()


def test_v3_state_position_is_corrected_for_the_sampling_lag():
    stub = StubDriverV3(lag_ns=2_000_000, theta_dot=(0.5, -1.0, 0.0, 2.0, 0.25))
    link = _v3(stub, protocol=3)
    state = link.open(HELLO)
    assert not stub.of_kind(P.Kind.HELLO, version=2)  # protocol 3: no v2 HELLO
    expected = tuple(th - v * 0.002 for th, v in zip(THETA0, stub.theta_dot))
    assert state.theta_rad == pytest.approx(expected, abs=1e-15) and state.theta_dot_rad_s == stub.theta_dot
    link.close()
    stub.close()


@pytest.mark.parametrize("refuse, tick_ns, needle", [
    (2, 10_000_000, r"refused the session: reason 2 \(busy: the driver cannot serve now\)"),
    (3, 10_000_000, r"refused the session: reason 3 \(fault: the robot is in a fault\)"),
    (0, 12_500_000, r"refused the session: its WELCOME gives a driver tick of 12500000 ns \(12.5 ms\); "
                    r"expected 1 ms to 10 ms"),
    (0, 500_000, r"driver tick of 500000 ns \(0.5 ms\)"),
])
def test_v3_refusal_fails_the_opening_naming_why(refuse, tick_ns, needle):
    stub = StubDriverV3(refuse=refuse, tick_ns=tick_ns)
    link = _v3(stub, connect_timeout_s=1.0)
    started = time.monotonic()
    with pytest.raises(LinkError, match=needle) as err:
        link.open(HELLO)
    assert "same key file" not in str(err.value) and time.monotonic() - started < 0.5  # at once, not at the timeout
    assert not stub.of_kind(P.Kind.COMMAND)  # a refused session is never opened
    stub.close()


def _until(link: HilLink, done, limit_s: float = 2.0, start: int = 0) -> list:
    """Paced exchanges (10 ms) until ``done(samples)`` or ``limit_s`` of wall time."""
    t0, out, k = time.monotonic(), [], start
    while time.monotonic() - t0 < limit_s and not done(out):
        time.sleep(max(0.0, t0 + (k - start) * DT - time.monotonic()))
        out.append(link.exchange(k, k * DT, _plan(THETA0)))
        k += 1
    return out


def test_v3_resumes_at_once_when_the_driver_restarted():
    stub = StubDriverV3()
    link = _v3(stub)
    link.open(HELLO)
    old_session = link.current_session
    _until(link, lambda s: len(s) >= 5)
    stub.restart()
    samples = _until(link, lambda s: len(s) > 2 and s[-1].status == LinkStatus.FRESH, start=5)
    counters = link.link_counters()
    assert (counters["restarts"], counters["resumed"]) == (1, 1) and link.current_session != old_session
    assert link.counters["restart_notices"] >= 1 and samples[-1].status == LinkStatus.FRESH
    assert len(samples) <= 5  # the notice starts the resume at once: a few steps, not resume_after
    resume_hellos = [r for r in stub.of_kind(P.Kind.HELLO) if r[2] not in (old_session,)]
    assert resume_hellos and all(r[3] & P.Flag.RESUME for r in resume_hellos)
    first_new = [r for r in stub.of_kind(P.Kind.COMMAND) if r[2] == link.current_session][0]
    assert not first_new[3] & P.Flag.HOLD and first_new[4].cmd_step >= 5  # the newest plan, not a HOLD
    assert counters["reconnecting_steps"] == sum(s.status == LinkStatus.RECONNECTING for s in samples)
    link.close()
    stub.close()


def test_v3_a_slow_driver_is_resumed_in_its_own_session_and_reconnecting_holds_the_state():
    stub = StubDriverV3()
    link = _v3(stub)
    link.open(HELLO)
    session = link.current_session
    _until(link, lambda s: len(s) >= 3)
    stub.stall()
    quiet = _until(link, lambda s: len(s) >= 10, start=3)  # 100 ms without an answer: > resume_after
    statuses = [s.status for s in quiet]
    assert LinkStatus.RECONNECTING in statuses and LinkStatus.TRIPPED not in statuses
    first_reconnecting = statuses.index(LinkStatus.RECONNECTING)
    assert set(statuses[:first_reconnecting]) == {LinkStatus.STALE} and 3 <= first_reconnecting <= 7  # ~50 ms
    held = quiet[-1].state
    assert all(s.state == held for s in quiet)  # the last good state is held while reconnecting
    assert stub.unstall() >= 10 + 2  # the old session's commands went on meanwhile, and resume HELLOs
    # the driver answers its backlog: old-session states, then WELCOMEs to resume HELLOs, which are stray now
    back = _until(link, lambda s: s and s[-1].status == LinkStatus.FRESH, start=13)
    assert back[-1].status == LinkStatus.FRESH and link.current_session == session  # nothing changed
    assert (link.resumed, link.restarts) == (0, 0) and link.link_counters()["reconnecting_steps"] >= 4
    _until(link, lambda s: len(s) >= 5, start=20)
    assert link.current_session == session and link.counters["stray"] >= 1 and link.status == LinkStatus.FRESH
    link.close()
    stub.close()


def test_v3_reconnecting_without_success_trips_after_the_reconnect_timeout():
    stub = StubDriverV3()
    link = _v3(stub, reconnect_timeout_s=0.2)
    link.open(HELLO)
    stub.mute = True
    muted = time.monotonic()
    samples = _until(link, lambda s: s and s[-1].status == LinkStatus.TRIPPED, limit_s=2.0)
    after = time.monotonic() - muted
    assert samples[-1].status == LinkStatus.TRIPPED and 0.05 + 0.2 <= after < 0.05 + 0.2 + 0.15
    assert "reconnecting for" in link.trip_reason and "reconnect_timeout 0.2 s" in link.trip_reason
    hellos = [r for r in stub.of_kind(P.Kind.HELLO) if r[3] & P.Flag.RESUME]
    assert len({r[2] for r in hellos}) >= 5  # a new session id each 20 ms round
    assert link.exchange(99, 0.99, _plan(THETA0)).status == LinkStatus.TRIPPED  # latched
    link.close()
    stub.close()


def test_v3_a_session_taken_over_by_another_is_not_resumed():
    stub = StubDriverV3()
    link = _v3(stub, watchdog_timeout_s=0.1)
    link.open(HELLO)
    stub.forget()  # the same driver process no longer knows the session: another one took the robot
    samples = _until(link, lambda s: s and s[-1].status == LinkStatus.TRIPPED, limit_s=1.0)
    assert samples[-1].status == LinkStatus.TRIPPED and LinkStatus.RECONNECTING not in [s.status for s in samples]
    assert "another session took the robot over" in link.trip_reason and link.counters["restart_notices"] >= 1
    assert not [r for r in stub.of_kind(P.Kind.HELLO) if r[3] & P.Flag.RESUME]
    link.close()
    stub.close()


def test_commands_sent_to_the_adapter_are_wrong_direction_and_count_as_auth():
    robot = ManualRobot()
    link = _opened(robot)
    command = P.Command(cmd_step=1, t_s=DT, brake_decel=10.0, points=(P.Point(theta_rad=THETA0, theta_dot_rad_s=ZEROS),))
    good = P.encode(P.Header(kind=P.Kind.COMMAND, session=robot.session, seq=9, stamp_ns=1), command, robot.key)
    robot.sock.sendto(good, link.local_address)                                  # authentic, but the wrong way
    robot.sock.sendto(good[:-1] + bytes([good[-1] ^ 1]), link.local_address)     # and with a wrong tag
    assert link.exchange(0, 0.0, _plan(THETA0)).status == LinkStatus.STALE
    assert link.counters["wrong_direction"] == 2 and link.auth_dropped == 2
    assert link.link_counters()["dropped"] == {"wrong_direction": 2}
    link.close()
    robot.sock.close()

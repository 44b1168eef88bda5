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


@pytest.mark.parametrize("version", [2, 3])
def test_a_robot_with_another_key_never_opens_a_session(version):
    with RunningEmulator(psk=bytes(32), protocol=version) as emu:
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


class SteppedClock:
    """The link's clock: the real one until :meth:`hold`, then a value the test moves (the waits
    inside an exchange stay real, and short), so that timeouts are judged without timing luck."""

    def __init__(self) -> None:
        self._held: int | None = None

    def __call__(self) -> int:
        return time.monotonic_ns() if self._held is None else self._held

    def hold(self) -> None:
        self._held = time.monotonic_ns()

    def advance(self, seconds: float) -> None:
        assert self._held is not None
        self._held += int(round(seconds * 1e9))


def _opened(robot: ManualRobot, clock_ns=time.monotonic_ns, **kw) -> HilLink:
    link = HilLink(_config(robot.port, **{"reply_timeout_s": 0.02, "watchdog_timeout_s": 5.0, **kw}),
                   clock_ns=clock_ns)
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
    clock = SteppedClock()
    link = _opened(robot, reply_timeout_s=0.005, watchdog_timeout_s=0.05, clock_ns=clock)
    clock.hold()
    age_s = link.sample().since_fresh_s  # of the opening's state when the clock stopped
    statuses = []
    while len(statuses) < 100 and (not statuses or statuses[-1] != LinkStatus.TRIPPED):
        statuses.append(link.exchange(len(statuses), len(statuses) * DT, _plan(THETA0)).status)
        clock.advance(DT)
    # stale while the newest state is at most the watchdog's 50 ms old, tripped at the first exchange after
    first_late = next(k for k in range(100) if k * DT + age_s > 0.05)
    assert statuses == [LinkStatus.STALE] * first_late + [LinkStatus.TRIPPED]
    assert "watchdog_timeout 0.05 s" in link.trip_reason
    robot.send_state(3, (1.0,) * 5)  # a late answer does not un-trip the link
    assert link.exchange(99, 0.99, _plan(THETA0)).status == LinkStatus.TRIPPED
    kinds = [P.decode(d, lambda h: robot.key).header.kind for d in _drain(robot.sock)]
    assert P.Kind.BYE in kinds and kinds[-1] == P.Kind.BYE  # nothing sent after the trip but BYE
    assert P.Kind.HELLO not in kinds and link.reconnecting_steps == 0  # v2: no resume, the v2 trip
    link.close()
    robot.sock.close()


@pytest.mark.parametrize("version", [2, 3])
def test_twenty_percent_loss_with_duplicates_reordering_delay_and_jitter_keeps_the_link_up(version):
    faults = FaultConfig(loss=0.2, duplicate=0.2, reorder=0.2, delay_s=0.02, jitter_s=0.003, seed=3)
    with RunningEmulator(faults=faults, protocol=version) as emu:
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


@pytest.mark.parametrize("version", [2, 3])
def test_a_second_session_restarts_the_plant_and_the_old_one_is_ignored(version):
    with RunningEmulator(protocol=version) as emu:
        first = HilLink(_config(emu.port), session=11)
        first.open(HELLO)
        second = HilLink(_config(emu.port), session=22)
        state = second.open(P.Hello(**{**HELLO.__dict__, "theta0_rad": (1.0,) * 5}))
        assert state.theta_rad == (1.0,) * 5
        first.exchange(0, 0.0, _plan((5.0,) * 5))
        samples = _paced(second, 10, cmd=lambda k: (1.0,) * 5)
        first.exchange(1, DT, _plan((5.0,) * 5))  # v3: the driver's RESTART notice names the same boot id:
        assert first.status != LinkStatus.RECONNECTING and first.resumed == 0  # taken over, not resumed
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

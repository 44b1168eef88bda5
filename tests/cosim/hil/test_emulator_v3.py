"""The emulator's version-3 robot, driven by a test-side client built on protocol.py, on a fake
clock: the handshake (a session opens on its first COMMAND; a recorded HELLO earns only a WELCOME),
driver ticks of 1, 4 and 10 ms against the 10 ms plan clock (one STATE per plan step, the echo,
sample_lag_ns, the interpolated reference), clamps, missed ticks, BYE, RESTART notices, the
simulated driver restart and the stall; the settings; and the ``emulate`` command once on the real
clock (properties only that no lateness can break). No FMU."""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cosim.hil import keys
from cosim.hil import protocol as P
from cosim.hil.emulator import EmulatorConfig, EmulatorConfigError, ModelPlant, RobotEmulator
from emulator_fakes import THETA0, Clock, ScriptedPlant, loopback_socket

MS = 1_000_000
PSK = bytes(range(7, 39))
REPO = Path(__file__).resolve().parents[3]


class Client:
    """The adapter side of version 3 by hand, on protocol.py: HELLO, WELCOME, COMMANDs, STATEs."""

    def __init__(self, session: int = 0x1234, psk: bytes = PSK, resume: bool = False) -> None:
        self.session, self.psk = session, psk
        self.sock = loopback_socket()
        self.seq = 0
        self.nonce = keys.new_nonce()
        self.key: bytes | None = None
        self.welcome: P.Welcome | None = None
        self.resume = resume
        self.hello_key = keys.hello_key(psk, version=3)

    def datagram(self, kind: P.Kind, payload, *, flags=P.Flag.NONE, key: bytes | None = None, seq=None,
                 version: int = 3) -> bytes:
        if seq is None:
            self.seq += 1
            seq = self.seq
        header = P.Header(kind=kind, session=self.session, seq=seq, stamp_ns=seq * 1000, flags=flags, version=version)
        return P.encode(header, payload, key if key is not None else
                        (self.hello_key if kind == P.Kind.HELLO else self.key))

    def hello(self, step_s: float = 0.01) -> bytes:
        """A new HELLO datagram (seq + 1); kept as ``last_hello``, as a recorder on the wire would."""
        self.last_hello = self.datagram(P.Kind.HELLO, P.Hello(step_s=step_s, noise_seed=0, tau_noise_scale=1.0,
                                                   friction_scale=1.0, backlash_scale=1.0, stiffness_scale=1.0,
                                                   theta0_rad=THETA0, nonce=self.nonce),
                             flags=P.Flag.RESUME if self.resume else P.Flag.NONE)
        return self.last_hello

    def command(self, cmd_step: int, points, brake: float = 100.0, **kw) -> bytes:
        plan = tuple(P.Point(theta_rad=tuple(th), theta_dot_rad_s=tuple(v)) for th, v in points)
        return self.datagram(P.Kind.COMMAND, P.Command(cmd_step=cmd_step, t_s=cmd_step * 0.01, brake_decel=brake,
                                                       points=plan), **kw)

    def hold(self, cmd_step: int = 0) -> bytes:
        return self.command(cmd_step, [((0.0,) * 5, (0.0,) * 5)], flags=P.Flag.HOLD)

    def receive(self, wait_s: float = 0.05) -> list[P.Message]:
        out = []
        while select.select([self.sock], [], [], wait_s)[0]:
            wait_s = 0.0
            data = self.sock.recv(4096)
            if data[5] in (P.Kind.WELCOME, P.Kind.RESTART):
                m = P.decode(data, lambda h: self.hello_key, accept=(P.Kind.WELCOME, P.Kind.RESTART), versions=(3,))
                if m.header.kind == P.Kind.WELCOME and m.payload.nonce_a == self.nonce:
                    self.welcome = m.payload
                    self.key = keys.session_key(self.psk, self.session, self.nonce, m.payload.nonce_r, version=3)
            else:
                m = P.decode(data, lambda h: self.key, accept=(P.Kind.STATE,), versions=(3,))
            out.append(m)
        return out


class Rig:
    """A version-3 emulator on a fake clock, fed through its socket and pumped by hand."""

    def __init__(self, **config) -> None:
        self.clock = Clock(5_000_000_000)
        self.plant = ScriptedPlant()
        self.emu = RobotEmulator(EmulatorConfig(port=0, psk=config.pop("psk", PSK), protocol=3, **config),
                                 self.plant, clock_ns=self.clock)
        self.emu.bind()

    def send(self, sock: socket.socket, data: bytes) -> None:
        sock.sendto(data, self.emu.address)
        self.emu.pump(1.0)  # returns as soon as the datagram is there (loopback: at once)

    def to(self, t_ns: int) -> None:
        """Jump the clock to ``t_ns`` and pump once (ticks further behind than one are missed)."""
        self.clock.now = t_ns
        self.emu.pump(0.0)

    def run_to(self, t_ns: int, step_ms: float = 1.0) -> None:
        """Move the clock to ``t_ns`` in steps of ``step_ms``, pumping at each (no tick missed)."""
        while self.clock.now < t_ns:
            self.to(min(t_ns, self.clock.now + int(step_ms * MS)))

    def open(self, client: Client, first=None) -> int:
        """HELLO, WELCOME, first COMMAND (``first()``, a HOLD unless given); the time the session
        became current."""
        self.send(client.sock, client.hello())
        client.receive()
        self.send(client.sock, first() if first is not None else client.hold())
        return self.clock.now

    def close(self) -> None:
        self.emu.close()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def _states(messages) -> list[P.State]:
    return [m.payload for m in messages if m.header.kind == P.Kind.STATE]


ACCEL = (80.0, -50.0, 0.0, 30.0, -95.0)


def _traj(t_s: float):
    """The constant-acceleration motion the plans describe: from rest at THETA0."""
    return (tuple(th + 0.5 * a * t_s * t_s for th, a in zip(THETA0, ACCEL)), tuple(a * t_s for a in ACCEL))


def _plan_for(step: int, n: int = 4):
    """Points j of the plan of cmd_step ``step``: the motion at the end of step step + j."""
    return [_traj((step + 1 + j) * 0.01) for j in range(n)]


# --- handshake -------------------------------------------------------------------------------


def test_hello_earns_only_a_welcome_and_the_first_command_opens_the_session(rig):
    a = Client()
    rig.send(a.sock, a.hello())
    (welcome,) = a.receive()
    assert welcome.header.kind == P.Kind.WELCOME and welcome.header.version == 3
    w = welcome.payload
    assert w.nonce_a == a.nonce and w.tick_ns == 10 * MS and w.refuse_reason == 0 and len(w.boot_id) == 8
    assert not welcome.header.flags & P.Flag.REFUSED
    rig.to(rig.clock.now + 50 * MS)
    assert rig.plant.starts == 0 and rig.plant.sent == [] and a.receive() == []  # pending: nothing moves
    rig.send(a.sock, a.hold())
    (state,) = _states(a.receive())
    assert (state.tick, state.applied_step, state.cmd_seq) == (0, -1, 0) and rig.plant.starts == 1
    summary = rig.emu.summary_dict()
    assert (summary["sessions"], summary["pending_sessions"], summary["protocol"]) == (1, 1, 3)


def test_a_resent_hello_gets_the_same_welcome_and_another_step_is_refused_with_reason_1(rig):
    a = Client()
    rig.send(a.sock, a.hello())
    rig.send(a.sock, a.hello())
    first, again = a.receive()
    assert first.payload == again.payload and again.header.seq == first.header.seq + 1
    assert rig.emu.summary_dict()["pending_sessions"] == 1
    b = Client(session=0x99)
    rig.send(b.sock, b.hello(step_s=0.02))
    (refusal,) = b.receive()
    assert refusal.header.flags & P.Flag.REFUSED and refusal.payload.refuse_reason == P.RefuseReason.STEP_S
    assert rig.emu.counters["hello_refused"] == 1


def test_a_v2_hello_is_dropped_as_bad_version_and_gets_no_answer(rig):
    a = Client()
    v2 = a.datagram(P.Kind.HELLO, P.Hello(step_s=0.01, noise_seed=0, tau_noise_scale=1.0, friction_scale=1.0,
                                          backlash_scale=1.0, stiffness_scale=1.0, theta0_rad=THETA0, nonce=a.nonce),
                    key=keys.hello_key(PSK), version=2)
    rig.send(a.sock, v2)
    assert a.receive() == [] and rig.emu.counters["bad_version"] == 1


def test_a_recorded_hello_earns_a_welcome_only_never_displacing_the_session_or_restarting_the_plant(rig):
    old = Client(session=0x1111)
    rig.open(old)
    recorded = old.last_hello                   # an earlier session's HELLO, as recorded on the wire
    old_welcome = old.welcome
    a = Client(session=0x2222)                  # a new run takes over
    t0 = rig.open(a, lambda: a.command(0, [((1.0,) * 5, (0.0,) * 5)] * 3))
    assert rig.plant.starts == 2
    rig.run_to(t0 + 20 * MS)
    a.receive()
    attacker = loopback_socket()
    for data in (recorded, recorded, a.last_hello):  # twice the old one, then the current session's own
        rig.send(attacker, data)
    welcomes = [P.decode(m, lambda h: a.hello_key, versions=(3,)).payload for m in _read_all(attacker)]
    assert len(welcomes) == 3                   # answered: harmless, opening needs the session key
    assert welcomes[0].nonce_a == old.nonce and welcomes[0].nonce_r != old_welcome.nonce_r  # a fresh handshake
    assert welcomes[1] == welcomes[0]           # resent: the same WELCOME
    assert welcomes[2].nonce_r == a.welcome.nonce_r  # the current session's content, nothing new
    # the attacker cannot tag a COMMAND for that pending session: it has no psk
    rig.send(attacker, old.command(5, [((9.0,) * 5, (0.0,) * 5)], key=bytes(32)))
    rig.run_to(t0 + 40 * MS)
    assert rig.plant.starts == 2 and all(cmd != (9.0,) * 5 for cmd, _ in rig.plant.sent)
    states = _states(a.receive())
    assert [s.tick for s in states] == [3, 4]   # session a goes on
    c = rig.emu.counters
    assert c["replayed"] == 1 and c["bad_tag"] == 1 and c["sessions"] == 2 and c["welcomes_repeated"] == 2


def _read_all(sock: socket.socket) -> list[bytes]:
    out = []
    while select.select([sock], [], [], 0.05 if not out else 0.0)[0]:
        out.append(sock.recv(4096))
    return out


def test_a_session_switch_with_resume_keeps_the_plan_and_its_clock_and_without_resume_restarts(rig):
    a = Client(session=0xA)
    plan = _plan_for(0, 17)
    t0 = rig.open(a, lambda: a.command(0, plan))
    rig.run_to(t0 + 30 * MS)
    b = Client(session=0xB, resume=True)
    rig.send(b.sock, b.hello())
    b.receive()
    rig.run_to(t0 + 35 * MS)
    rig.send(b.sock, b.command(3, _plan_for(3, 14)))
    (first,) = _states(b.receive())
    assert first.tick == 0 and (first.applied_step, first.applied_point) == (0, 2)  # a's plan kept, echoed
    assert rig.plant.starts == 1
    rig.run_to(t0 + 50 * MS)
    states = _states(b.receive())
    # on a's plan clock (boundaries at 40 and 50 ms, not 45 and 55): b's plan entered for step 3
    assert [(s.tick, s.applied_step, s.applied_point, s.sample_lag_ns) for s in states] == [(1, 3, 0, 0),
                                                                                          (2, 3, 1, 0)]
    assert len(rig.plant.sent) == 5 and rig.plant.sent[-1][0] == pytest.approx(_traj(0.05)[0], abs=1e-9)
    assert [m.payload.tick for m in a.receive()][-1] == 3  # a's STATEs ended when b became current
    rig.send(a.sock, a.command(5, plan))        # the old session is over
    assert rig.emu.counters["unknown_session"] == 1
    (notice,) = a.receive()
    assert notice.header.kind == P.Kind.RESTART and notice.header.session == 0xA
    c = Client(session=0xC)                     # a new run: no RESUME, the plant restarts
    rig.send(c.sock, c.hello())
    c.receive()
    rig.send(c.sock, c.hold())
    (tick0,) = _states(c.receive())
    assert rig.plant.starts == 2 and tick0.applied_step == -1 and tick0.theta_rad == THETA0


# --- ticks -----------------------------------------------------------------------------------

def _run_on_the_plan_clock(rig: Rig, client: Client, steps: int, plan_for=_plan_for, brake: float = 100.0):
    """Open with plan 0, then send plan n at plan-clock time n·10 ms, pumping every 1 ms."""
    t0 = rig.open(client, lambda: client.command(0, plan_for(0), brake=brake))
    states = _states(client.receive())
    seqs = {0: client.seq}
    for ms in range(1, steps * 10 + 1):
        rig.to(t0 + ms * MS)
        if ms % 10 == 0 and ms // 10 < steps:
            rig.send(client.sock, client.command(ms // 10, plan_for(ms // 10), brake=brake))
            seqs[ms // 10] = client.seq
        states += _states(client.receive(wait_s=0.0 if ms % 10 else 0.05))
    return t0, states, seqs


@pytest.mark.parametrize("tick_ms", [1, 4, 10])
def test_each_tick_rate_gives_one_state_per_plan_step_echoing_the_plan_clock(tick_ms):
    rig = Rig(tick_ms=float(tick_ms))
    try:
        a = Client()
        steps = 20
        t0, states, seqs = _run_on_the_plan_clock(rig, a, steps)
        assert a.welcome.tick_ns == tick_ms * MS
        assert [s.tick for s in states] == list(range(steps + 1))  # tick 0, then exactly one per plan step
        for s in states[1:]:
            assert (s.applied_step, s.applied_point) == (s.tick - 1, 0), s.tick
            assert s.cmd_seq == seqs[s.tick - 1]
            assert s.t_s == pytest.approx(s.tick * 0.01)
            want = 0 if tick_ms != 4 else (2 * MS if s.tick % 2 else 0)  # 4 ms: sampled at 12, 20, 32, 40 ms ...
            assert s.sample_lag_ns == want, s.tick
            assert s.interp_clamps == 0 and s.missed_commands == 0 and s.missed_ticks == 0
        # the reference sent to the servo at every tick's end lies on the plan's motion, between points too
        assert len(rig.plant.sent) == steps * 10 // tick_ms
        for k, (theta, vel) in enumerate(rig.plant.sent, start=1):
            want_theta, want_vel = _traj(k * tick_ms * 1e-3)
            assert theta == pytest.approx(want_theta, abs=1e-9) and vel == pytest.approx(want_vel, abs=1e-7), k
        # the STATE measures the robot at its sample time: boundary + lag
        for s in states[1:]:
            want_theta, _ = _traj(s.tick * 0.01 + s.sample_lag_ns / 1e9)
            assert s.theta_rad == pytest.approx(want_theta, abs=1e-9)
        summary = rig.emu.summary_dict()
        assert summary["tick_ms"] == float(tick_ms) and summary["ticks"] == len(rig.plant.sent)
        assert summary["interp_clamps"] == 0 and summary["missed_ticks"] == 0
    finally:
        rig.close()


def test_an_inconsistent_plan_is_clamped_to_its_brake_decel_and_counted():
    rig = Rig(tick_ms=4.0)
    try:
        a = Client()
        jump = [(tuple(th + 1.0 for th in THETA0), (0.0,) * 5)] * 3  # 1 rad in 10 ms from rest: 20000 rad/s2
        t0 = rig.open(a, lambda: a.command(0, jump, brake=100.0))
        rig.run_to(t0 + 40 * MS)
        states = _states(a.receive())
        assert states[-1].interp_clamps >= 1 and rig.emu.summary_dict()["interp_clamps"] == states[-1].interp_clamps
        velocities = [v for _, v in rig.plant.sent]
        prev = (0.0,) * 5
        for v in velocities:
            assert max(abs(x - y) for x, y in zip(v, prev)) / 0.004 <= 100.0 + 1e-6  # |a| <= brake_decel
            prev = v
        assert rig.plant.sent[-1][0][0] < THETA0[0] + 0.2  # the reference did not jump to the point
    finally:
        rig.close()


@pytest.mark.parametrize("tick_ms, away_ms, late_ticks", [(2.0, 9, 3), (10.0, 20, 1)])
def test_ticks_the_emulator_was_late_for_are_run_in_order_and_its_motion_is_the_on_time_one(tick_ms, away_ms,
                                                                                             late_ticks):
    """The emulated robot's drive runs on while the emulator's process is late (a host's lateness,
    not the robot's): up to one plan step's worth of late ticks (one at least: at a 10 ms tick a
    held setpoint measured 163-200 rad/s2 in a loaded soak) are run at once, with the same
    setpoints an on-time process gives (holding the setpoint made the servo stop and catch up)."""
    late, on_time = Rig(tick_ms=tick_ms), Rig(tick_ms=tick_ms)
    try:
        a, b = Client(), Client()
        t0 = late.open(a, lambda: a.command(0, _plan_for(0, 17)))
        t1 = on_time.open(b, lambda: b.command(0, _plan_for(0, 17)))
        late.run_to(t0 + 6 * MS, step_ms=tick_ms)
        late.to(t0 + (6 + away_ms) * MS)          # away: the ticks that ended meanwhile are due at once
        on_time.run_to(t1 + (6 + away_ms) * MS, step_ms=tick_ms)
        assert late.emu.counters["late_ticks"] == late_ticks and late.emu.counters["missed_ticks"] == 0
        assert late.plant.sent == on_time.plant.sent
        # the STATEs: the on-time ones, but one for the plan steps that passed while it was away
        late_ticks_seen, on_time_ticks = [s.tick for s in _states(a.receive())], [s.tick for s in _states(b.receive())]
        assert late_ticks_seen[-1] == on_time_ticks[-1] and set(late_ticks_seen) <= set(on_time_ticks)
    finally:
        late.close()
        on_time.close()


def test_ticks_missed_beyond_a_plan_step_are_skipped_and_the_plan_clock_follows_the_wall_clock():
    rig = Rig(tick_ms=2.0)
    try:
        a = Client()
        t0 = rig.open(a, lambda: a.command(0, _plan_for(0, 17)))
        rig.run_to(t0 + 6 * MS, step_ms=2.0)
        before = len(rig.plant.sent)
        rig.to(t0 + 37 * MS)                    # the process was away 31 ms: ticks ending 8 .. 36 are due
        states = _states(a.receive())
        # the last plan step's worth (5 ticks of 2 ms, ending 28 .. 36) is run; the 10 before it skipped
        assert rig.emu.counters["missed_ticks"] == 10 and rig.emu.counters["late_ticks"] == 4
        assert rig.emu.counters["ticks"] == before + 5 and rig.emu.counters["tick_overruns"] == 1
        # through the skipped ticks the robot's servo held its last setpoint, for one plan step's
        # worth (5 ticks; further behind, the plant's time falls behind instead of a longer burst)
        held = rig.plant.sent[before:before + 5]
        assert all(cmd == rig.plant.sent[before - 1][0] and v == (0.0,) * 5 for cmd, v in held)
        # boundary 1 passed in the skipped ticks: no STATE of its own. The ticks run (ending 28 .. 36)
        # each send the STATE of a boundary they reach, in order: boundary 2's at its first tick run
        # (8 ms late, after the skip: missed_ticks tells), boundary 3's at the tick ending at 30 ms
        assert [(s.tick, s.sample_lag_ns, s.missed_ticks) for s in states] == [(0, 0, 0), (2, 8 * MS, 10),
                                                                             (3, 0, 10)]
        # boundaries 1 and 2 began with no new plan; boundary 3's segment is decided in the tick after
        # its sample (the tick ending at 32 ms), so its STATE does not count it yet
        assert states[-1].missed_commands == 2
        # each STATE is its own tick's measurement: boundary 2's (28 ms) is not boundary 3's (30 ms)
        assert states[1].theta_rad != states[2].theta_rad
        # afterwards the reference moves on with a bounded acceleration toward the plan
        prev = rig.plant.sent[-1][1]
        for ms in range(39, 80, 2):
            rig.to(t0 + ms * MS)
            v = rig.plant.sent[-1][1]
            assert max(abs(x - y) for x, y in zip(v, prev)) / 0.002 <= 100.0 + 1e-6
            prev = v
    finally:
        rig.close()


def test_a_tick_run_late_at_a_10_ms_tick_sends_its_own_state_before_the_next_ones(rig):
    # the process wakes 20 ms after the tick ending at 10 ms: the ticks ending at 20 and 30 ms are
    # run at once, in order, and each sends the STATE of its boundary (none is skipped: no missed tick)
    a = Client()
    t0 = rig.open(a, lambda: a.command(0, _plan_for(0, 17)))
    rig.run_to(t0 + 10 * MS, step_ms=10.0)
    first = _states(a.receive())
    rig.to(t0 + 30 * MS)
    late = _states(a.receive())
    assert [s.tick for s in first] == [0, 1] and rig.emu.counters["late_ticks"] == 1
    assert [(s.tick, s.sample_lag_ns, s.missed_ticks) for s in late] == [(2, 0, 0), (3, 0, 0)]
    assert late[0].theta_rad != late[1].theta_rad  # each its own tick's measurement


def test_a_tick_run_late_decides_its_boundary_without_the_commands_read_on_waking(rig):
    # the process wakes at 30 ms with the ticks ending at 20 and 30 ms due, and reads a plan then:
    # the tick deciding boundary 1 (10 ms) runs without it, as it had not arrived by that tick's
    # end; the tick after it enters it (entered at boundary 1, it would start a step early)
    a = Client()
    t0 = rig.open(a, lambda: a.command(0, _plan_for(0, 17)))
    rig.run_to(t0 + 10 * MS, step_ms=10.0)
    assert [s.tick for s in _states(a.receive())] == [0, 1]
    rig.clock.now = t0 + 30 * MS
    rig.send(a.sock, a.command(2, _plan_for(2, 17)))
    late = _states(a.receive())
    assert [(s.tick, s.applied_step, s.applied_point) for s in late] == [(2, 0, 1), (3, 2, 0)]
    assert rig.emu.counters["late_ticks"] == 1


def test_after_bye_the_robot_follows_its_plan_and_brakes_to_rest_without_states(rig):
    a = Client()
    t0, _, _ = _run_on_the_plan_clock(rig, a, 5, plan_for=lambda k: _plan_for(k, 3))
    rig.send(a.sock, a.datagram(P.Kind.BYE, P.Bye()))
    rig.run_to(t0 + 400 * MS)
    assert _states(a.receive()) == []
    sent = rig.plant.sent                         # one per 10 ms tick: sent[k] ends at (k + 1)·10 ms
    assert sent[4][0] == pytest.approx(_traj(0.05)[0], abs=1e-9)  # plan 4's point 0, before the BYE
    following = sent[5:7]                         # after it: plan 4's points 1, 2 (the motion at 60 and 70 ms)
    assert following[0][0] == pytest.approx(_traj(0.06)[0], abs=1e-9)
    assert following[1][0] == pytest.approx(_traj(0.07)[0], abs=1e-9)
    speeds = [max(abs(x) for x in v) for _, v in sent[7:]]
    assert speeds[0] > 0 and speeds[-1] == 0.0 and all(b <= a + 1e-9 for a, b in zip(speeds, speeds[1:]))
    for (_, v0), (_, v1) in zip(sent[6:], sent[7:]):
        assert max(abs(x - y) for x, y in zip(v0, v1)) / 0.01 <= 100.0 + 1e-6


# --- restart ---------------------------------------------------------------------------------


def test_a_simulated_driver_restart_brakes_the_robot_and_answers_the_old_session_with_restart():
    rig = Rig(tick_ms=4.0, restart_at_s=(0.1,), restart_gap_ms=150.0)
    try:
        a = Client()
        old_boot = None
        t0 = rig.open(a, lambda: a.command(0, _plan_for(0, 3)))
        old_boot = a.welcome.boot_id
        for ms in range(1, 100):
            rig.to(t0 + ms * MS)
            if ms % 10 == 0:
                rig.send(a.sock, a.command(ms // 10, _plan_for(ms // 10, 3)))
        a.receive()
        rig.to(t0 + 100 * MS)                   # the restart: the socket closes
        assert rig.emu.counters["restarts"] == 1
        lost = a.command(10, _plan_for(10, 3))
        a.sock.sendto(lost, rig.emu.address)    # nobody listens: lost
        before_gap = len(rig.plant.sent)
        rig.run_to(t0 + 250 * MS)
        assert rig.emu.counters["commands_applied"] == 10 and _states(a.receive()) == []
        gap = rig.plant.sent[before_gap - 1:]
        # the robot's drive: plan 9 to its end (the motion at 100..120 ms), then braking at 100 rad/s2
        speeds = [max(abs(x) for x in v) for _, v in gap]
        assert speeds[0] > 4.0 and speeds[-1] == 0.0
        for (_, v0), (_, v1) in zip(gap, gap[1:]):
            assert max(abs(x - y) for x, y in zip(v0, v1)) / 0.004 <= 100.0 + 1e-6
        at_rest = rig.plant.sent[-1][0]
        # back: a COMMAND of the session it forgot gets a RESTART notice, at most one per 50 ms
        rig.send(a.sock, a.command(25, _plan_for(25, 3)))
        rig.send(a.sock, a.command(26, _plan_for(26, 3)))
        (notice,) = a.receive()
        assert notice.header.kind == P.Kind.RESTART and notice.header.session == a.session
        assert notice.header.seq == 1 and notice.payload.seen_seq == a.seq - 1
        assert notice.payload.boot_id != old_boot
        assert rig.emu.counters["restart_notices"] == 1 and rig.emu.counters["restart_notices_withheld"] == 1
        rig.run_to(t0 + 310 * MS)
        rig.send(a.sock, a.datagram(P.Kind.BYE, P.Bye()))  # a BYE too, 50 ms later
        assert [m.header.kind for m in a.receive()] == [P.Kind.RESTART]
        # the resume: a new handshake with RESUME, welcomed with the new boot id; the plant is kept
        b = Client(session=0xB0, resume=True)
        rig.send(b.sock, b.hello())
        b.receive()
        assert b.welcome.boot_id == notice.payload.boot_id
        rig.send(b.sock, b.hold(cmd_step=31))
        (tick0,) = _states(b.receive())
        assert tick0.applied_step == -1 and rig.plant.starts == 1 and tick0.theta_rad == at_rest
        assert rig.emu.summary_dict()["restarts"] == 1
    finally:
        rig.close()


def test_the_new_driver_brakes_from_the_measured_state_when_it_comes_back_during_motion():
    rig = Rig(tick_ms=10.0, restart_at_s=(0.05,), restart_gap_ms=0.0)
    try:
        a = Client()
        t0 = rig.open(a, lambda: a.command(0, _plan_for(0, 17)))
        rig.run_to(t0 + 200 * MS, step_ms=10.0)
        sent = rig.plant.sent
        # from the measured 4 rad/s (motor 0 at 50 ms) the own 100 rad/s2 brings it to rest in 40 ms
        v = [s[1][0] for s in sent]
        assert v[4] == pytest.approx(4.0) and v[5] < v[4] and v[-1] == 0.0
        assert all(abs(b - a) <= 1.0 + 1e-9 for a, b in zip(v[4:], v[5:]))
    finally:
        rig.close()


# --- settings --------------------------------------------------------------------------------


@pytest.mark.parametrize("kwargs, needle", [
    ({"tick_ms": 0.5}, "tick_ms (--tick-ms): expected a driver tick of 1 to 10 ms, got 0.5"),
    ({"tick_ms": 11}, "tick_ms (--tick-ms): expected a driver tick of 1 to 10 ms, got 11"),
    ({"protocol": 4}, "protocol (--protocol): expected 2 or 3, got 4"),
    ({"brake_decel_rad_s2": 0.0}, "brake_decel_rad_s2 (--brake-decel): expected a finite deceleration > 0"),
    ({"restart_at_s": (-1.0,)}, "restart_at_s (--restart-at): expected session times in (0, 1e6] s, got -1.0"),
    ({"restart_gap_ms": -5.0}, "restart_gap_ms (--restart-gap-ms): expected 0 to 60000 ms, got -5.0"),
    ({"protocol": 2, "tick_ms": 4.0}, "tick_ms (--tick-ms): 4.0 needs protocol 3; expected 10.0 with --protocol 2"),
    ({"protocol": 2, "restart_at_s": (1.0,)}, "restart_at_s (--restart-at): (1.0,) needs protocol 3"),
    ({"restart_gap_ms": 50.0}, "restart_gap_ms (--restart-gap-ms): 50.0 given without restart_at_s (--restart-at)"),
])
def test_bad_v3_settings_are_refused_naming_them(kwargs, needle):
    with pytest.raises(EmulatorConfigError) as err:
        EmulatorConfig(**kwargs)
    assert needle in str(err.value)


def test_the_emulate_command_refuses_a_bad_tick_naming_the_option():
    done = subprocess.run([sys.executable, "-m", "cosim", "emulate", "--port", "0", "--tick-ms", "20"],
                          capture_output=True, text=True, timeout=60, cwd=REPO)
    assert done.returncode == 2 and "--tick-ms" in done.stderr and "got 20.0" in done.stderr


def test_the_plant_model_is_stepped_with_the_driver_tick():
    hello = P.Hello(step_s=0.01, noise_seed=0, tau_noise_scale=0.0, friction_scale=1.0, backlash_scale=1.0,
                    stiffness_scale=1.0, theta0_rad=THETA0, nonce=bytes(16))
    finals = {}
    for tick_ms in (1.0, 4.0, 10.0):
        plant = ModelPlant(step_s=tick_ms / 1e3)
        plant.start(hello)
        n = int(round(40 / tick_ms))            # 40 ms of a 2 rad/s ramp on motor 0
        for k in range(1, n + 1):
            t = k * tick_ms / 1e3
            reading = plant.step((THETA0[0] + 2.0 * t,) + THETA0[1:], (2.0, 0.0, 0.0, 0.0, 0.0))
        finals[tick_ms] = reading.theta_rad[0]
    # the same 40 ms of motion whatever the tick (so each step lasted its tick): near 0.08 rad
    assert all(abs(v - 0.08) < 0.01 for v in finals.values()), finals
    plant = ModelPlant(step_s=0.004)
    plant.start(hello)
    for k in range(1, 11):                      # 10 steps of 4 ms are 40 ms, not 100 ms
        reading = plant.step((THETA0[0] + 2.0 * k * 0.004,) + THETA0[1:], (2.0, 0.0, 0.0, 0.0, 0.0))
    assert abs(reading.theta_rad[0] - 0.08) < 0.01


def test_the_stalled_motor_is_frozen_where_it_is_at_a_4_ms_tick_and_the_injection_is_recorded():
    rig = Rig(tick_ms=4.0, stall_motor="W", stall_at_s=0.03)
    try:
        a = Client()
        t0, states, _ = _run_on_the_plan_clock(rig, a, 6)
        w = 3
        frozen_from = next(k for k, (cmd, _) in enumerate(rig.plant.sent) if (k + 1) * 4 >= 30)  # tick ending 32 ms
        assert frozen_from == 7
        frozen = {cmd[w] for cmd, _ in rig.plant.sent[frozen_from:]}
        assert frozen == {rig.plant.sent[frozen_from - 1][0][w]} and all(v[w] == 0.0
                                                                         for _, v in rig.plant.sent[frozen_from:])
        assert rig.plant.sent[-1][0][0] == pytest.approx(_traj(0.06)[0][0], abs=1e-9)  # the others follow
        summary = rig.emu.summary_dict()
        # the first STATE measured with the motor frozen: boundary 3's, sampled at 32 ms, echoing plan 2
        assert summary["stall_injected_tick"] == 3 and summary["stall_injected_applied_step"] == 2
        assert (states[3].tick, states[3].applied_step) == (3, 2)
        assert [s.applied_step for s in states][-1] == 5  # the echo goes on as if it followed
    finally:
        rig.close()


def test_the_emulate_command_serves_v3_at_a_4_ms_tick_and_restarts_its_driver(tmp_path):
    """The CLI end to end on the real clock (the plant model in process: no FMU needed at 4 ms).
    Only properties that hold however late the loaded machine runs are asserted."""
    summary_path = tmp_path / "summary.json"
    proc = subprocess.Popen([sys.executable, "-m", "cosim", "emulate", "--port", "0", "--tick-ms", "4",
                             "--restart-at", "0.3", "--restart-gap-ms", "50", "--summary-json", str(summary_path)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("emulator listening on 127.0.0.1:"), line + proc.stderr.read()
        port = int(line.rsplit(":", 1)[1])
        a = Client(psk=keys.NO_KEY)
        to = ("127.0.0.1", port)
        a.sock.sendto(a.hello(), to)
        a.receive(wait_s=10.0)
        assert a.welcome is not None and a.welcome.tick_ns == 4 * MS
        a.sock.sendto(a.hold(), to)
        states, notices = [], []
        deadline = time.monotonic() + 20.0
        step = 1
        while not notices and time.monotonic() < deadline:
            for m in a.receive(wait_s=0.01):
                (notices if m.header.kind == P.Kind.RESTART else states).append(m)
            a.sock.sendto(a.hold(step), to)
            step += 1
        assert states and states[0].payload.tick == 0
        assert all(s.payload.sample_lag_ns % (2 * MS) == 0 for s in states)  # tick ends on 4 ms, boundaries on 10
        assert [s.payload.tick for s in states] == sorted({s.payload.tick for s in states})  # one per plan step
        assert notices and notices[0].payload.boot_id != a.welcome.boot_id and notices[0].header.session == a.session
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0 and "emulator stopped:" in out, err
    summary = json.loads(summary_path.read_text())
    assert (summary["protocol"], summary["tick_ms"], summary["restarts"], summary["sessions"]) == (3, 4.0, 1, 1)


def _granted_here() -> tuple[int, int]:
    """(policy, niceness) this process obtains when it asks for a real-time priority (then undone)."""
    from cosim.core.realtime import PriorityGrant

    grant = PriorityGrant().acquire()
    try:
        return os.sched_getscheduler(0), os.getpriority(os.PRIO_PROCESS, 0)
    finally:
        grant.restore()


@pytest.mark.parametrize("extra", [[], ["--no-rt-priority"]])
def test_the_emulate_command_serves_at_the_priority_the_os_grants_unless_told_not_to(extra):
    before = (os.sched_getscheduler(0), os.getpriority(os.PRIO_PROCESS, 0))
    expected = before if extra else _granted_here()
    proc = subprocess.Popen([sys.executable, "-m", "cosim", "emulate", "--port", "0", "--tick-ms", "4", *extra],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("emulator listening on "), line + proc.stderr.read()
        got = (os.sched_getscheduler(proc.pid), os.getpriority(os.PRIO_PROCESS, proc.pid))
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=30)
    assert got == expected and proc.returncode == 0


def test_a_flipped_bit_anywhere_in_a_command_is_dropped_and_never_applied_or_crashes(rig):
    a = Client()
    t0 = rig.open(a)
    rig.run_to(t0 + 10 * MS)
    good = a.command(1, [((1.0,) * 5, (0.0,) * 5)])
    applied = rig.emu.counters["commands_applied"]
    header_checked = set(range(0, 6 * 8)) | set(range(36 * 8, 40 * 8))  # magic, version, kind; n_points
    for bit in range(len(good) * 8):
        data = bytearray(good)
        data[bit // 8] ^= 1 << (bit % 8)
        auth = rig.emu.auth_dropped
        rig.emu.handle(bytes(data), a.sock.getsockname())
        if bit not in header_checked:
            assert rig.emu.auth_dropped == auth + 1, bit  # the tag (or, for the session id, no key) catches it
    for junk in (b"", b"MIHL", bytes(64), good[:-1], good + b"\0", b"MIHL\x03\x06" + bytes(46)):
        rig.emu.handle(junk, a.sock.getsockname())
    rig.run_to(t0 + 30 * MS)
    assert rig.emu.counters["commands_applied"] == applied  # not one forged command applied
    assert [s.tick for s in _states(a.receive())][-1] == 3  # and the session goes on

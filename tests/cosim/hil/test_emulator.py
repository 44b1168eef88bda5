"""The emulator's robot side, driven by hand on a fake clock: plan following and braking, the
echo, plan order, authentication (forgery, replay, recorded HELLO, foreign address), v1 peers,
the stalled motor, the tap, burst loss and jitter. No FMU, no real-time waits."""

from __future__ import annotations

import json
import logging
import random
import select
import socket
import struct
import zlib

import pytest

from cosim.hil import keys
from cosim.hil import protocol as P
from cosim.hil.emulator import EmulatorConfig, FaultConfig, FaultyChannel, RobotEmulator
from emulator_fakes import THETA0, Clock, ScriptedPlant, loopback_socket

DT = 0.01
STEP_NS = 10_000_000
PSK = bytes(range(7, 39))


class Adapter:
    """The adapter side by hand: HELLO, WELCOME, COMMANDs with its own sequence numbers."""

    def __init__(self, emu: RobotEmulator, session: int = 0x1234, psk: bytes = PSK) -> None:
        self.emu, self.session, self.psk = emu, session, psk
        self.sock = loopback_socket()
        self.seq = 0
        self.nonce = keys.new_nonce()
        self.key: bytes | None = None

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()[:2]

    def datagram(self, kind: P.Kind, payload, *, flags=P.Flag.NONE, key: bytes | None = None, seq=None) -> bytes:
        if seq is None:
            self.seq += 1
            seq = self.seq
        header = P.Header(kind=kind, session=self.session, seq=seq, stamp_ns=seq * 1000, flags=flags)
        return P.encode(header, payload, key if key is not None else
                        (keys.hello_key(self.psk) if kind == P.Kind.HELLO else self.key))

    def hello(self) -> bytes:
        return self.datagram(P.Kind.HELLO, P.Hello(step_s=DT, noise_seed=0, tau_noise_scale=1.0, friction_scale=1.0,
                                                   backlash_scale=1.0, stiffness_scale=1.0, theta0_rad=THETA0,
                                                   nonce=self.nonce))

    def command(self, cmd_step: int, points, brake: float = 100.0, **kw) -> bytes:
        return self.datagram(P.Kind.COMMAND, P.Command(cmd_step=cmd_step, t_s=cmd_step * DT, brake_decel=brake,
                                                       points=tuple(P.Point(theta_rad=th, theta_dot_rad_s=v)
                                                                    for th, v in points)), **kw)

    def receive(self) -> list[P.Message]:
        out = []
        while select.select([self.sock], [], [], 0.2)[0]:
            data = self.sock.recv(4096)
            if data[5] == P.Kind.WELCOME:
                m = P.decode(data, lambda h: keys.hello_key(self.psk))
                if m.payload.nonce_a == self.nonce:
                    self.key = keys.session_key(self.psk, self.session, self.nonce, m.payload.nonce_r)
            else:
                m = P.decode(data, lambda h: self.key)
            out.append(m)
            if not select.select([self.sock], [], [], 0.0)[0]:
                break
        return out


class Rig:
    """An emulator on a fake clock, fed through its socket and pumped by hand."""

    def __init__(self, **config) -> None:
        self.clock = Clock(1_000_000_000)
        self.plant = ScriptedPlant()
        config.setdefault("protocol", 2)
        self.emu = RobotEmulator(EmulatorConfig(port=0, psk=config.pop("psk", PSK), **config), self.plant,
                                 clock_ns=self.clock)
        self.emu.bind()

    def send(self, sock: socket.socket, data: bytes) -> None:
        sock.sendto(data, self.emu.address)
        self.emu.pump(1.0)  # returns as soon as the datagram is there (loopback: at once)

    def tick(self, n: int = 1) -> None:
        for _ in range(n):
            self.clock.now += STEP_NS
            self.emu.pump(0.0)

    def open(self, adapter: Adapter) -> list[P.Message]:
        self.send(adapter.sock, adapter.hello())
        return adapter.receive()

    def close(self) -> None:
        self.emu.close()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def _plan(n: int = 10):
    """Points j: every motor at 1 + 0.1 j rad moving at 5 rad/s (the last one too, so braking has work)."""
    return [((1.0 + 0.1 * j,) * 5, (5.0,) * 5) for j in range(n)]


def _design_brake(theta, v, b, dt):
    """The braking law as the design writes it, independently of cosim.hil.protocol.brake_step."""
    a = min(max(-v / dt, -b), b)
    v1 = v + a * dt
    return theta + v * dt + 0.5 * a * dt * dt, (0.0 if abs(v1) <= 1e-12 * max(1.0, abs(v)) else v1)


def test_the_handshake_answers_welcome_then_state_tick_zero(rig):
    a = Adapter(rig.emu)
    welcome, state = rig.open(a)
    assert welcome.header.kind == P.Kind.WELCOME and welcome.payload.nonce_a == a.nonce
    assert state.header.kind == P.Kind.STATE and state.payload.tick == 0 and state.payload.applied_step == -1
    assert state.header.seq == welcome.header.seq + 1


def test_commands_withheld_the_robot_follows_points_1_to_9_then_brakes_with_the_law(rig):
    a = Adapter(rig.emu)
    rig.open(a)
    rig.send(a.sock, a.command(5, _plan()))
    rig.tick(15)
    states = [m.payload for m in a.receive() if m.header.kind == P.Kind.STATE]
    assert [s.tick for s in states] == list(range(1, 16))
    assert [(s.applied_step, s.applied_point) for s in states] == [(5, j) for j in range(15)]
    assert all(s.cmd_seq == 2 for s in states)  # the one command applied, echoed all along
    plan = _plan()
    assert rig.plant.sent[:10] == [(tuple(th), tuple(v)) for th, v in plan]  # point 0, then 1..9 exactly
    theta, v = plan[-1][0][0], plan[-1][1][0]
    for tick in range(10, 15):  # past the end: from the last target, the design's law at 100 rad/s2
        theta, v = _design_brake(theta, v, 100.0, DT)
        assert rig.plant.sent[tick] == ((theta,) * 5, (v,) * 5), tick
    assert v == 0.0 and rig.plant.sent[14][1] == (0.0,) * 5  # stopped from 5 rad/s in 5 ticks
    c = rig.emu.counters
    assert (c["commands_applied"], c["plan_points_followed"], c["braking_ticks"], c["missed_commands"]) == (1, 9, 5, 14)


def test_a_newer_plan_restarts_at_point_0_and_an_older_one_never_replaces_it(rig):
    a = Adapter(rig.emu)
    rig.open(a)
    rig.send(a.sock, a.command(5, _plan()))
    rig.tick(3)                                        # points 0, 1, 2 of plan 5
    newer = [((2.0,) * 5, (0.0,) * 5)] * 4
    rig.send(a.sock, a.command(8, newer))              # seq 3
    older_seq = a.datagram(P.Kind.COMMAND, P.Command(cmd_step=6, t_s=0.06, brake_decel=1.0, points=(
        P.Point(theta_rad=(9.0,) * 5, theta_dot_rad_s=(0.0,) * 5),)), seq=2)
    rig.send(a.sock, older_seq)                        # an older seq: late
    rig.send(a.sock, a.command(7, [((9.0,) * 5, (0.0,) * 5)]))  # a newer seq but an older plan (step 7 < 8)
    rig.tick(2)
    states = [m.payload for m in a.receive() if m.header.kind == P.Kind.STATE]
    assert [(s.applied_step, s.applied_point) for s in states[-5:]] == [(5, 0), (5, 1), (5, 2), (8, 0), (8, 1)]
    assert all(cmd[0] != (9.0,) * 5 for cmd, _ in rig.plant.sent)
    assert rig.emu.counters["late"] == 2 and rig.emu.auth_dropped == 0
    rig.send(a.sock, a.command(9, [((3.0,) * 5, (0.0,) * 5)]))
    rig.send(a.sock, a.command(10, [((4.0,) * 5, (0.0,) * 5)]))  # two before one tick: the newest wins
    rig.tick()
    assert rig.plant.sent[-1][0] == (4.0,) * 5 and a.receive()[-1].payload.applied_step == 10


def test_a_plan_that_arrives_after_the_robot_ran_ahead_is_entered_at_its_point_for_this_tick(rig):
    # A stalled controller: the robot follows plan 5 for six ticks (plan clock 5..10); the next plan
    # was labelled 8 before the stall. Entering it at point 0 would step the robot back three ticks
    # along its path; the plan clock says tick 11 is its point 3.
    a = Adapter(rig.emu)
    rig.open(a)
    rig.send(a.sock, a.command(5, _plan()))
    rig.tick(6)
    late = [((2.0 + 0.1 * j,) * 5, (1.0,) * 5) for j in range(6)]
    rig.send(a.sock, a.command(8, late))
    rig.tick(2)
    states = [m.payload for m in a.receive() if m.header.kind == P.Kind.STATE]
    assert [(s.applied_step, s.applied_point) for s in states[-3:]] == [(5, 5), (8, 3), (8, 4)]
    assert rig.plant.sent[-2][0] == late[3][0] and rig.plant.sent[-1][0] == late[4][0]
    assert rig.emu.counters["plans_entered_late"] == 1
    # a plan wholly behind the robot's clock (next tick: clock 13; plan 9 has points for 9 and 10):
    # braking on from the current target
    behind = [((7.0,) * 5, (0.0,) * 5)] * 2
    rig.send(a.sock, a.command(9, behind))
    rig.tick()
    echo = a.receive()[-1].payload
    assert (echo.applied_step, echo.applied_point) == (9, 4)  # clock 13 = plan 9's point 4, past its end
    assert rig.plant.sent[-1][0] != behind[0][0]  # never stepped back to the stale plan's points
    theta, v = _design_brake(late[4][0][0], late[4][1][0], 100.0, DT)
    assert rig.plant.sent[-1] == ((theta,) * 5, (v,) * 5)


def test_hold_discards_the_plan_and_keeps_the_last_target(rig):
    a = Adapter(rig.emu)
    rig.open(a)
    rig.send(a.sock, a.command(5, _plan()))
    rig.tick(2)
    rig.send(a.sock, a.command(7, [((0.0,) * 5, (0.0,) * 5)], flags=P.Flag.HOLD))
    rig.tick(3)
    assert rig.plant.sent[2:] == [(_plan()[1][0], (0.0,) * 5)] * 3  # point 1's position, no velocity
    assert a.receive()[-1].payload.applied_point == 1 and rig.emu.counters["plan_points_followed"] == 1
    rig.send(a.sock, a.command(6, [((9.0,) * 5, (0.0,) * 5)]))  # older than the HOLD of step 7
    rig.tick()
    assert rig.emu.counters["late"] == 1 and rig.plant.sent[-1][0] == _plan()[1][0]


def _total_drops(emu) -> int:
    return sum(emu.counters[r.value] for r in P.DropReason)


def test_a_flipped_bit_anywhere_in_a_command_is_dropped_and_counted(rig):
    a = Adapter(rig.emu)
    rig.open(a)
    good = a.command(5, _plan(1))
    header_checked = set(range(0, 6 * 8)) | set(range(36 * 8, 40 * 8))  # magic, version, kind; n_points
    for bit in range(len(good) * 8):
        data = bytearray(good)
        data[bit // 8] ^= 1 << (bit % 8)
        before, auth = _total_drops(rig.emu), rig.emu.auth_dropped
        rig.emu.handle(bytes(data), a.address)
        assert _total_drops(rig.emu) == before + 1, bit
        if bit not in header_checked:
            assert rig.emu.auth_dropped == auth + 1, bit  # the tag (or, for the session id, no key) catches it
    rig.tick()
    assert rig.emu.counters["commands_applied"] == 0  # not one forged command applied


def test_replays_within_a_session_and_of_a_recorded_hello_are_dropped_and_counted(rig):
    a = Adapter(rig.emu)
    rig.open(a)
    hello_bytes = a.datagram(P.Kind.HELLO, P.Hello(step_s=DT, noise_seed=0, tau_noise_scale=1.0, friction_scale=1.0,
                                                   backlash_scale=1.0, stiffness_scale=1.0, theta0_rad=THETA0,
                                                   nonce=a.nonce), seq=1)  # the HELLO as recorded on the wire
    command = a.command(5, _plan(1))
    attacker = loopback_socket()
    rig.send(a.sock, command)
    rig.tick()
    rig.send(attacker, command)                  # the same authentic bytes from elsewhere: a replay
    rig.send(a.sock, command)                    # from the peer: a network duplicate
    rig.send(attacker, hello_bytes)              # the current session's HELLO from elsewhere
    b = Adapter(rig.emu, session=0x5678)         # a new session takes over
    rig.open(b)
    rig.send(attacker, hello_bytes)              # session 1's recorded HELLO: must not restart it
    rig.send(a.sock, hello_bytes)                # even from its original address
    rig.send(attacker, b.command(9, _plan(1), key=bytes(32)))  # another key
    c = rig.emu.counters
    assert (c["replayed"], c["duplicate"], c["bad_tag"], c["sessions"]) == (4, 1, 1, 2)
    assert rig.emu.auth_dropped == 5 and c["commands_applied"] == 1
    rig.tick()
    assert b.receive()[-1].payload.tick == 1     # session 2 still runs: tick 1 after its tick 0


def test_an_authentic_command_from_another_address_is_applied_and_counted_foreign(rig):
    a = Adapter(rig.emu)
    rig.open(a)
    moved = loopback_socket()
    rig.send(moved, a.command(5, _plan(1)))
    rig.tick()
    assert rig.emu.counters["commands_applied"] == 1 and rig.emu.counters["foreign_applied"] == 1
    rig.send(a.sock, a.command(6, _plan(1)))
    rig.tick()
    assert rig.emu.counters["foreign_applied"] == 1 and rig.emu.summary_dict()["foreign_applied"] == 1


def test_without_a_key_the_address_is_what_counts():
    rig = Rig(psk=None)
    a = Adapter(rig.emu, psk=keys.NO_KEY)
    rig.open(a)
    rig.send(loopback_socket(), a.command(5, _plan(1)))
    rig.tick()
    assert rig.emu.counters["foreign_address"] == 1 and rig.emu.counters["commands_applied"] == 0
    rig.close()


def _v1_hello() -> bytes:
    body = struct.pack("<4sBBHIIQ", b"MIHL", 1, 1, 0, 77, 1, 5) + struct.pack("<di4d5d", 0.01, 0, 1, 1, 1, 1, *THETA0)
    return body + struct.pack("<I", zlib.crc32(body))


def test_a_v1_peer_gets_one_clear_log_line(rig, caplog):
    peer = loopback_socket()
    with caplog.at_level(logging.ERROR, logger="cosim.hil.emulator"):
        for _ in range(4):
            rig.send(peer, _v1_hello())
    lines = [r.getMessage() for r in caplog.records]
    assert lines == [f"peer at 127.0.0.1:{peer.getsockname()[1]} speaks HIL protocol v1; this side speaks v2 "
                     f"(authenticated plan streaming): update the adapter (rebuild HilAdapter.fmu)"]
    assert rig.emu.summary_dict()["v1_datagrams"] == 4 and rig.emu.counters["sessions"] == 0


def test_the_stalled_motor_is_frozen_where_it_is_and_the_injection_is_recorded():
    rig = Rig(stall_motor="W", stall_at_s=0.03)
    a = Adapter(rig.emu)
    rig.open(a)
    w = 3
    for k in range(6):
        rig.send(a.sock, a.command(k, [((1.0 + k,) * 5, (100.0,) * 5)]))
        rig.tick()
    sent = rig.plant.sent
    assert [c[w] for c, _ in sent] == [1.0, 2.0, 3.0, 3.0, 3.0, 3.0]  # frozen at tick 4 where the motor was
    assert [v[w] for _, v in sent[3:]] == [0.0] * 3
    assert [c[0] for c, _ in sent] == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]  # the others follow
    summary = rig.emu.summary_dict()
    assert summary["stall_injected_tick"] == 4 and summary["stall_injected_applied_step"] == 3
    assert [m.payload.applied_step for m in a.receive()][-1] == 5  # the robot still echoes what it was told
    rig.close()


def test_the_tap_sees_every_datagram_delivered_and_the_summary_file_has_the_counters(tmp_path):
    tap = loopback_socket()
    rig = Rig(tap_port=tap.getsockname()[1])
    a = Adapter(rig.emu)
    rig.open(a)
    command = a.command(1, _plan(2))
    rig.send(a.sock, command)
    seen = []
    while select.select([tap], [], [], 0.5)[0] and len(seen) < 2:
        seen.append(tap.recv(4096))
    assert seen[1] == command and seen[0][5] == P.Kind.HELLO
    rig.emu.write_summary(tmp_path / "s.json")
    summary = json.loads((tmp_path / "s.json").read_text())
    assert {"ticks", "commands_applied", "missed_commands", "plan_points_followed", "braking_ticks", "auth_dropped",
            "foreign_applied", "stall_injected_tick", "stall_injected_applied_step", "v1_datagrams",
            "sessions"} <= set(summary)
    assert summary["stall_injected_tick"] is None and summary["sessions"] == 1
    rig.close()


def _run_lengths(schedule: list[bool]) -> list[int]:
    runs, n = [], 0
    for lost in schedule + [False]:
        if lost:
            n += 1
        elif n:
            runs.append(n)
            n = 0
    return runs


def test_burst_loss_loses_its_fraction_in_bursts_of_the_given_lengths_deterministically():
    faults = FaultConfig(burst_loss=0.1, burst_len=(3, 5), seed=4)
    channel = FaultyChannel(faults, DT, random.Random("x"))
    schedule = [not channel.schedule(k) for k in range(40_000)]
    assert 0.09 < sum(schedule) / len(schedule) < 0.11
    runs = _run_lengths(schedule)
    assert set(runs) == {3, 4, 5}
    again = FaultyChannel(faults, DT, random.Random("x"))
    assert [not again.schedule(k) for k in range(40_000)] == schedule  # seeded: the same faults


def test_jitter_spreads_delays_uniformly_around_the_delay():
    channel = FaultyChannel(FaultConfig(delay_s=0.02, jitter_s=0.005, seed=1), DT, random.Random(1))
    delays = [channel.schedule(0)[0] / 1e6 for _ in range(5000)]
    assert 15.0 <= min(delays) < 15.2 and 24.8 < max(delays) <= 25.0
    assert 19.8 < sum(delays) / len(delays) < 20.2
    clipped = FaultyChannel(FaultConfig(delay_s=0.001, jitter_s=0.005, seed=1), DT, random.Random(1))
    assert min(clipped.schedule(0)[0] for _ in range(1000)) == 0  # clipped at 0, never negative

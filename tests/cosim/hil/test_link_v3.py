"""The adapter's link with protocol v3: against a scripted v3 driver (negotiation, refusals, the
sampling-lag correction, resume, a taken-over session), then through the v3 emulator (auto
negotiation, a 4 ms driver tick, a simulated driver restart).

Loopback only, every wait bounded; the helpers (stand-in plant, emulator thread, a hand-driven
v2 robot) are test_link.py's.
"""

from __future__ import annotations

import logging
import socket
import threading
import time

import pytest

from cosim.hil import keys
from cosim.hil import protocol as P
from cosim.hil.link import HilLink, LinkError, LinkStatus

from test_link import (DT, HELLO, PSK, THETA0, ZEROS, ManualRobot, RunningEmulator, SteppedClock, _config, _opened,
                       _paced, _plan)


# --- protocol v3, against a scripted v3 driver ----------------------------------------------------

class StubDriverV3:
    """A minimal v3 driver on a thread: WELCOME for a HELLO (pending session), the first COMMAND
    makes a session current, one STATE per COMMAND of it, RESTART for a COMMAND of a session it
    does not know. ``mute`` stops every answer (:meth:`stall` keeps what arrives meanwhile and
    :meth:`unstall` answers it all, in order: a driver that was only slow); :meth:`restart`
    forgets every session and draws a new boot id (a restarted process), :meth:`forget` forgets
    them keeping the boot id (another session took over). Records every datagram as (version,
    kind, session, flags, payload)."""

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


def test_v3_resumes_at_once_when_the_driver_restarted(caplog):
    stub = StubDriverV3()
    link = _v3(stub)
    link.open(HELLO)
    old_session = link.current_session
    _until(link, lambda s: len(s) >= 5)
    stub.restart()
    with caplog.at_level(logging.WARNING, logger="cosim.hil.link"):
        samples = _until(link, lambda s: len(s) > 2 and s[-1].status == LinkStatus.FRESH, start=5)
    counters = link.link_counters()
    assert (counters["restarts"], counters["resumed"]) == (1, 1) and link.current_session != old_session
    assert link.counters["restart_notices"] >= 1 and samples[-1].status == LinkStatus.FRESH
    # the notice started the resume, not resume_after without a state
    assert any("resuming the session (the driver restarted (RESTART notice))" in r.getMessage()
               for r in caplog.records)
    resume_hellos = [r for r in stub.of_kind(P.Kind.HELLO) if r[2] not in (old_session,)]
    assert resume_hellos and all(r[3] & P.Flag.RESUME for r in resume_hellos)
    assert counters["reconnecting_steps"] == sum(s.status == LinkStatus.RECONNECTING for s in samples)
    # A restarted driver gets HOLD (it brakes to rest on its own) up to the exchange that published
    # its first state; from the next one on the controller's commands, which have seen it, go through.
    first_fresh = 5 + [s.status for s in samples].index(LinkStatus.FRESH)
    _until(link, lambda s: len(s) >= 3, start=5 + len(samples))
    new = [r for r in stub.of_kind(P.Kind.COMMAND) if r[2] == link.current_session]
    assert new[0][3] & P.Flag.HOLD
    assert all(r[3] & P.Flag.HOLD for r in new if r[4].cmd_step <= first_fresh), \
        ([(r[4].cmd_step, bool(r[3] & P.Flag.HOLD)) for r in new], first_fresh)
    assert [r[4].cmd_step for r in new if not r[3] & P.Flag.HOLD][:1] == [first_fresh + 1]
    link.close()
    stub.close()


def test_v3_a_slow_driver_is_resumed_in_its_own_session_and_reconnecting_holds_the_state():
    stub = StubDriverV3()
    link = _v3(stub)
    link.open(HELLO)
    session = link.current_session
    _until(link, lambda s: len(s) >= 3)
    stub.stall()
    quiet = _until(link, lambda s: len(s) >= 13, start=3)  # 130 ms without an answer: > resume_after
    statuses = [s.status for s in quiet]
    assert LinkStatus.RECONNECTING in statuses and LinkStatus.TRIPPED not in statuses
    first_reconnecting = statuses.index(LinkStatus.RECONNECTING)
    assert first_reconnecting >= 1 and set(statuses[:first_reconnecting]) == {LinkStatus.STALE}  # after 80 ms
    held = quiet[-1].state
    assert all(s.state == held for s in quiet)  # the last good state is held while reconnecting
    assert stub.unstall() >= 13 + 1  # the old session's commands went on meanwhile, and resume HELLOs
    # the driver answers its backlog: old-session states, then WELCOMEs to resume HELLOs, which are stray now
    back = _until(link, lambda s: s and s[-1].status == LinkStatus.FRESH, start=16)
    assert back[-1].status == LinkStatus.FRESH and link.current_session == session  # nothing changed
    assert (link.resumed, link.restarts) == (0, 0) and link.link_counters()["reconnecting_steps"] >= 4
    _until(link, lambda s: len(s) >= 5, start=23)
    assert link.current_session == session and link.counters["stray"] >= 1 and link.status == LinkStatus.FRESH
    link.close()
    stub.close()


def test_v3_reconnecting_without_success_trips_after_the_reconnect_timeout():
    stub = StubDriverV3()
    clock = SteppedClock()
    link = HilLink(_config(stub.port, reply_timeout_s=0.004, reconnect_timeout_s=0.2), clock_ns=clock)
    link.open(HELLO)
    stub.mute = True
    clock.hold()
    age_s = link.sample().since_fresh_s
    samples, k = [], 0
    while k < 200 and not (samples and samples[-1].status == LinkStatus.TRIPPED):
        samples.append(link.exchange(k, k * DT, _plan(THETA0)))
        clock.advance(DT)
        k += 1
    statuses = [s.status for s in samples]
    # stale until the newest state is over resume_after old, then reconnecting; tripped at the first
    # exchange over reconnect_timeout (0.2 s) after the resume began
    resume_at = next(k for k in range(200) if k * DT + age_s > link.config.resume_after_s)
    tripped_at = next(k for k in range(resume_at, 200) if (k - resume_at) * DT > 0.2 + 1e-12)
    assert statuses == ([LinkStatus.STALE] * resume_at + [LinkStatus.RECONNECTING] * (tripped_at - resume_at)
                        + [LinkStatus.TRIPPED]), statuses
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
    command = P.Command(cmd_step=1, t_s=DT, brake_decel=10.0,
                        points=(P.Point(theta_rad=THETA0, theta_dot_rad_s=ZEROS),))
    good = P.encode(P.Header(kind=P.Kind.COMMAND, session=robot.session, seq=9, stamp_ns=1), command, robot.key)
    robot.sock.sendto(good, link.local_address)                                  # authentic, but the wrong way
    robot.sock.sendto(good[:-1] + bytes([good[-1] ^ 1]), link.local_address)     # and with a wrong tag
    assert link.exchange(0, 0.0, _plan(THETA0)).status == LinkStatus.STALE
    assert link.counters["wrong_direction"] == 2 and link.auth_dropped == 2
    assert link.link_counters()["dropped"] == {"wrong_direction": 2}
    link.close()
    robot.sock.close()


# --- protocol v3 through the emulator ---------------------------------------------------------------

@pytest.mark.parametrize("version", [2, 3])
def test_auto_speaks_the_version_of_the_driver(version):
    with RunningEmulator(protocol=version) as emu:
        link = HilLink(_config(emu.port))  # protocol 0: a v3 and a v2 HELLO
        link.open(HELLO)
        samples = _paced(link, 20)
        link.close()
    assert link.protocol == version and link.link_counters()["protocol"] == version
    assert emu.emulator.counters["bad_version"] >= 1  # the driver dropped the HELLO of the other version
    assert emu.emulator.counters["sessions"] == 1 and emu.emulator.auth_dropped == 0
    assert sum(s.status == LinkStatus.FRESH for s in samples) >= 15 and link.dropped == 0


def test_a_link_fixed_to_v2_is_not_served_by_a_v3_driver():
    with RunningEmulator(protocol=3) as emu:
        link = HilLink(_config(emu.port, protocol=2, connect_timeout_s=0.3))
        with pytest.raises(LinkError, match="no STATE from the robot"):
            link.open(HELLO)
    assert emu.emulator.counters["bad_version"] >= 3 and emu.emulator.counters["sessions"] == 0


def test_a_4_ms_driver_tick_is_taken_and_its_states_are_corrected_to_the_plan_points(monkeypatch):
    from cosim.hil import link_transport

    raw: list[P.State] = []

    def recording_decode(data, key_for, **kw):
        message = P.decode(data, key_for, **kw)
        if message.header.kind == P.Kind.STATE:
            raw.append(message.payload)
        return message

    monkeypatch.setattr(link_transport, "decode", recording_decode)  # what the link decodes, before correcting
    with RunningEmulator(protocol=3, tick_ms=4.0) as emu:
        link = HilLink(_config(emu.port))
        link.open(HELLO)
        used: list[P.State] = []
        for sample in _paced(link, 40, cmd=lambda k: tuple(t + 0.002 * k for t in THETA0)):
            if sample.status == LinkStatus.FRESH:
                used.append(sample.state)
        link.close()
    assert link.tick_ms == 4.0 and link.protocol == 3 and len(used) >= 30
    assert {s.sample_lag_ns for s in raw} >= {0, 2_000_000}  # ticks at 4 ms: boundaries hit, or 2 ms past
    by_tick = {(s.tick, s.cmd_seq): s for s in raw}
    lagged = 0
    for state in used:
        source = by_tick[(state.tick, state.cmd_seq)]
        lag_s = source.sample_lag_ns * 1e-9
        assert state.theta_rad == pytest.approx(tuple(th - v * lag_s for th, v in
                                                      zip(source.theta_rad, source.theta_dot_rad_s)), abs=1e-12)
        lagged += source.sample_lag_ns > 0 and any(source.theta_dot_rad_s)
    assert lagged >= 5  # moving, and sampled past the boundary: corrected


def test_v3_resumes_after_a_driver_restart_and_is_fresh_again_within_100_ms_of_its_return():
    restart_s, gap_s = 0.3, 0.3  # the gap is longer than the 0.2 s watchdog: only a resume keeps the link
    with RunningEmulator(protocol=3, restart_at_s=(restart_s,), restart_gap_ms=gap_s * 1e3) as emu:
        link = HilLink(_config(emu.port))
        before_open = time.monotonic()
        link.open(HELLO)
        timeline = []
        t0 = time.monotonic()
        for k in range(120):  # 1.2 s
            time.sleep(max(0.0, t0 + k * DT - time.monotonic()))
            timeline.append((time.monotonic(), link.exchange(k, k * DT, _plan(THETA0)).status))
        link.close()
    statuses = [status for _, status in timeline]
    assert LinkStatus.TRIPPED not in statuses and LinkStatus.RECONNECTING in statuses
    counters = link.link_counters()
    assert (counters["restarts"], counters["resumed"]) == (1, 1) and emu.emulator.counters["restarts"] == 1
    assert counters["reconnecting_steps"] == statuses.count(LinkStatus.RECONNECTING) >= 5
    first_reconnecting = statuses.index(LinkStatus.RECONNECTING)
    back_fresh = next(t for t, status in timeline[first_reconnecting:] if status == LinkStatus.FRESH)
    # the driver is back at most restart_s + gap_s after the session opened (which was after before_open)
    assert back_fresh - (before_open + restart_s + gap_s) < 0.1
    assert statuses[-20:].count(LinkStatus.FRESH) >= 15  # and it stays up in the new session
    c = emu.emulator.counters
    assert c["sessions"] == 2, c
    # the old session's commands that reached the restarted driver: unknown to it (auth), each answered
    # with a RESTART notice or withheld (at most one per 50 ms); nothing else unauthenticated
    assert emu.emulator.auth_dropped == c["unknown_session"] == c["restart_notices"] + c["restart_notices_withheld"], \
        (c["unknown_session"], c["restart_notices"], c["restart_notices_withheld"], emu.emulator.auth_dropped)

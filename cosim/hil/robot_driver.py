"""The robot emulator's version-3 driver: handshake, plan clock, interpolated ticks, RESTART notices
and simulated driver restarts (:class:`DriverV3`; :class:`cosim.hil.emulator.RobotEmulator` runs it
with ``protocol=3``, and keeps the socket, the fault channels and the counters).

What it does (``docs/hil-protocol.md``, version 3):

- A HELLO (step_s 0.01) earns a WELCOME (tick_ns, boot_id) and a *pending* session; nothing else
  changes. Only the latest pending session is kept; a resent HELLO gets the same WELCOME again.
  Another step_s gets a WELCOME with REFUSED (reason 1).
- The pending session's first authentic COMMAND makes it current: the previous session ends; the
  plant restarts at theta0 with the HELLO's parameters unless the HELLO has RESUME (a plant that
  never started starts anyway); a STATE tick 0 answers. A switch with RESUME keeps the plan
  being followed and its plan clock.
- Once the plant has started the driver ticks every ``tick_ms`` for ever (sessions or not): at
  each plan-clock boundary (every 10 ms) the v2 decision gives a step target
  (:func:`cosim.hil.robot_session.decide_step`); the interpolator moves the servo's reference
  toward it; one STATE per plan step, sampled at the first tick ending at or after the boundary.
  BYE only stops the STATEs: the plan is followed and braked past its end.
- A COMMAND or BYE of a session it does not know gets a RESTART notice (at most one per 50 ms).
- Ticks the process missed (it ran late) are skipped, not run in a burst: the robot's servo holds
  its last setpoint through them (the plant is stepped with it), the plan steps that passed are
  decided at once, and the reference's clamp bounds its acceleration.
- A simulated restart (``restart_at_s``) forgets sessions, handshakes, nonces and commands,
  draws a new boot_id and closes the socket for ``restart_gap_ms``; the robot's drive goes on
  following the last plan and braking past it; the new driver brakes from the measured state.
"""

from __future__ import annotations

import collections
import logging
import math
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING

from cosim.hil import keys
from cosim.hil.emulated_plant import PlantReading
from cosim.hil.errors import PlantError
from cosim.hil.protocol import (BOOT_ID_BYTES, VERSION_3, Command, DropReason, Flag, Header, Hello, Kind,
                                Message, ProtocolError, RefuseReason, Restart, State, Welcome, brake_step,
                                decode, encode)
from cosim.hil.robot_session import PlanState, decide_step, move_reference, segment_accel, snap_to_target

if TYPE_CHECKING:  # the emulator imports this module
    from cosim.hil.emulator import RobotEmulator

log = logging.getLogger("cosim.hil.emulator")

__all__ = ["DriverV3", "SessionV3"]

_PLAN_STEP_S = 0.01
_PLAN_STEP_NS = 10_000_000
_RESTART_NOTICE_GAP_NS = 50_000_000   # at most one RESTART notice per 50 ms
_MAX_HELD_TICKS = 1000                # missed ticks the plant is stepped through (more: it falls behind)
_REMEMBERED_NONCES = 4096
_ECHOES_KEPT = 64                     # decisions remembered for the STATE that samples them


@dataclass(kw_only=True)
class SessionV3:
    """One version-3 session (pending until its first authentic COMMAND, then current)."""

    session: int
    peer: tuple[str, int]
    hello: Hello
    nonce_r: bytes
    key: bytes
    out_seq: int = 0
    newest_rx_seq: int = 0
    newest_step: int = -1
    last_cmd_ns: int = 0
    open: bool = True
    hello_flags: Flag = Flag.NONE  # the HELLO's header flags (RESUME)
    tick_base: int = 0             # the plan-clock boundary of its STATE tick 0
    missed_commands: int = 0       # plan steps of this session that began with no new plan
    interp_clamps: int = 0         # decisions of this session whose reference acceleration was clamped
    missed_ticks: int = 0          # driver ticks skipped during this session

    @property
    def resume(self) -> bool:
        return bool(self.hello_flags & Flag.RESUME)


@dataclass(frozen=True)
class _Echo:
    """What a decision applied: the STATE that samples its segment's end echoes it."""

    applied_step: int
    applied_point: int
    cmd_seq: int
    cmd_stamp_ns: int


class DriverV3:
    """The version-3 robot behind :class:`~cosim.hil.emulator.RobotEmulator` (see the module docstring)."""

    def __init__(self, emu: "RobotEmulator") -> None:
        self.emu = emu
        self.config = emu.config
        self.tick_ns = emu.config.tick_ns
        self.counters = emu.counters
        self._psk = keys.NO_KEY
        self._hello_key = keys.hello_key(keys.NO_KEY, version=VERSION_3)
        self.boot_id = os.urandom(BOOT_ID_BYTES)
        self.session: SessionV3 | None = None
        self.pending: SessionV3 | None = None
        self._nonces: collections.deque[bytes] = collections.deque(maxlen=_REMEMBERED_NONCES)
        self._nonce_set: set[bytes] = set()
        self._notice_seq = 0
        self._last_notice_ns: int | None = None
        # the robot (None until the plant first starts)
        self.drive: PlanState | None = None
        self.reading: PlantReading | None = None
        self.theta_r: tuple[float, ...] = ()
        self.v_r: tuple[float, ...] = ()
        self._seg_accel: tuple[float, ...] = ()
        self._servo: tuple[tuple[float, ...], tuple[float, ...]] | None = None
        self._next_tick_end_ns = 0
        self._plan0_ns = 0
        self._next_decide = 0          # the next plan-clock boundary to decide at
        self._next_sample = 1          # the next boundary a STATE samples
        self._echoes: dict[int, _Echo] = {}
        self._plant_start_ns = 0
        self._restarts_left: list[float] = []
        self.gap_until_ns: int | None = None
        self._stall_index = emu.stall_index
        self._stall_theta: float | None = None

    def set_psk(self, psk: bytes) -> None:
        """The pre-shared key the emulator bound with (its v3 hello key follows)."""
        self._psk = psk
        self._hello_key = keys.hello_key(psk, version=VERSION_3)

    # --- clock ---------------------------------------------------------------------------------

    def next_event_ns(self) -> int | None:
        """When the driver next has something to do (a tick's end, the end of a restart gap)."""
        events = []
        if self.drive is not None:
            events.append(self._next_tick_end_ns)
        if self.gap_until_ns is not None:
            events.append(self.gap_until_ns)
        return min(events) if events else None

    # --- datagrams -----------------------------------------------------------------------------

    def _key_for(self, header: Header) -> bytes | None:
        if header.kind == Kind.HELLO:
            return self._hello_key
        for s in (self.session, self.pending):
            if s is not None and header.session == s.session:
                return s.key
        return None

    def _drop(self, reason: DropReason) -> None:
        self.counters[reason.value] += 1

    def handle(self, data: bytes, address: tuple[str, int]) -> None:
        """One datagram delivered to the robot: checked, then dropped and counted or acted on."""
        try:
            message = decode(data, self._key_for, accept=(Kind.HELLO, Kind.COMMAND, Kind.BYE), versions=(VERSION_3,))
        except ProtocolError as exc:
            self._drop(exc.reason)
            self.emu.note_version_1(exc, address)
            if (exc.reason == DropReason.UNKNOWN_SESSION and exc.header is not None
                    and exc.header.kind in (Kind.COMMAND, Kind.BYE)):
                self._restart_notice(exc.header, address)
            return
        if message.header.kind == Kind.HELLO:
            self._hello(message, address)
        else:
            self._command_or_bye(message, address)

    def _send(self, s: SessionV3 | None, kind: Kind, payload, address: tuple[str, int], *, key: bytes,
              flags: Flag = Flag.NONE, session: int | None = None, seq: int | None = None) -> None:
        if seq is None:
            assert s is not None
            s.out_seq += 1
            seq = s.out_seq
        header = Header(kind=kind, session=s.session if session is None else session, seq=seq,
                        stamp_ns=self.emu.now_ns(), flags=flags, version=VERSION_3)
        self.emu.enqueue_out(encode(header, payload, key), address)

    def _welcome(self, s: SessionV3, address: tuple[str, int]) -> None:
        welcome = Welcome(nonce_a=s.hello.nonce, nonce_r=s.nonce_r, tick_ns=self.tick_ns, boot_id=self.boot_id)
        self._send(s, Kind.WELCOME, welcome, address, key=self._hello_key)

    def _hello(self, message: Message, peer: tuple[str, int]) -> None:
        hello: Hello = message.payload  # type: ignore[assignment]
        sid = message.header.session
        if not math.isclose(hello.step_s, _PLAN_STEP_S, rel_tol=1e-9):
            self.counters["hello_refused"] += 1
            log.error("HELLO from %s:%d refused: step_s %r, the plan clock of protocol 3 is %r s", *peer,
                      hello.step_s, _PLAN_STEP_S)
            refusal = Welcome(nonce_a=hello.nonce, nonce_r=keys.new_nonce(), tick_ns=self.tick_ns,
                              refuse_reason=int(RefuseReason.STEP_S), boot_id=self.boot_id)
            self._send(None, Kind.WELCOME, refusal, peer, key=self._hello_key, flags=Flag.REFUSED, session=sid,
                       seq=1)
            return
        for s in (self.session, self.pending):
            if s is not None and s.session == sid:
                if s.hello.nonce == hello.nonce:  # resent (or recorded): the same WELCOME, nothing else
                    self._welcome(s, peer)
                    self.counters["welcomes_repeated"] += 1
                else:  # a session id in use with another nonce: ambiguous keys, refused
                    self._drop(DropReason.STRAY)
                return
        if hello.nonce in self._nonce_set:
            # a recorded HELLO: answered (harmless: opening the session needs the psk), but counted
            self._drop(DropReason.REPLAYED)
        else:
            self._remember(hello.nonce)
        nonce_r = keys.new_nonce()
        s = SessionV3(session=sid, peer=peer, hello=hello, nonce_r=nonce_r, hello_flags=message.header.flags,
                      key=keys.session_key(self._psk, sid, hello.nonce, nonce_r, version=VERSION_3))
        self.pending = s
        self.counters["pending_sessions"] += 1
        self._welcome(s, peer)

    def _remember(self, nonce: bytes) -> None:
        if len(self._nonces) == self._nonces.maxlen:
            self._nonce_set.discard(self._nonces[0])
        self._nonces.append(nonce)
        self._nonce_set.add(nonce)

    def _command_or_bye(self, message: Message, address: tuple[str, int]) -> None:
        header = message.header
        current = self.session is not None and header.session == self.session.session
        s = self.session if current else self.pending
        assert s is not None  # _key_for gave a key only for these two
        keyed = self._psk != keys.NO_KEY
        foreign = address != s.peer
        if foreign and not keyed:  # without a key the address is all there is
            self._drop(DropReason.FOREIGN_ADDRESS)
            return
        seq = header.seq
        if seq <= s.newest_rx_seq:
            if foreign:
                self._drop(DropReason.REPLAYED)
            else:
                self._drop(DropReason.DUPLICATE if seq == s.newest_rx_seq else DropReason.LATE)
            return
        if header.kind == Kind.BYE:
            s.newest_rx_seq = seq
            if current:
                s.open = False
                log.info("session %08x closed by BYE; the robot follows its plan and brakes", s.session)
            else:
                self.pending = None
                log.info("pending session %08x withdrawn by BYE", s.session)
            return
        command: Command = message.payload  # type: ignore[assignment]
        if not s.open:
            self._drop(DropReason.STRAY)  # a COMMAND after its session's BYE
            return
        if command.cmd_step < s.newest_step:
            self._drop(DropReason.LATE)
            return
        now = self.emu.now_ns()
        if not current and not self._promote(s, now):
            return
        d = self.drive
        assert d is not None
        s.newest_rx_seq, s.newest_step, s.last_cmd_ns = seq, command.cmd_step, now
        d.pending, d.pending_hold = command, bool(header.flags & Flag.HOLD)
        d.pending_seq, d.pending_stamp_ns, d.pending_foreign = seq, header.stamp_ns, foreign
        if not current:
            self._send_state(s, tick=0, lag_ns=0, echo=self._current_echo())

    def _promote(self, s: SessionV3, now: int) -> bool:
        """Make the pending session ``s`` current; False when the plant could not restart."""
        restart_plant = self.drive is None or not s.resume
        if restart_plant:
            try:
                reading = self.emu.plant.start(s.hello)
            except PlantError as exc:
                self.counters["hello_refused"] += 1
                log.error("session %08x from %s:%d not opened: %s", s.session, *s.peer, exc)
                self.pending = None
                return False
            self._restart_robot(reading, now)
        else:
            s.tick_base = self._next_sample - 1
        if self.session is not None:
            log.info("session %08x ends: session %08x took over", self.session.session, s.session)
        self.session, self.pending = s, None
        s.last_cmd_ns = now
        self.counters["sessions"] += 1
        log.info("session %08x opened by %s:%d (%s)", s.session, *s.peer,
                 "plant restarted" if restart_plant else "resumed, plant kept")
        return True

    def _restart_robot(self, reading: PlantReading, now: int) -> None:
        """The plant has just (re)started at rest: a fresh drive, tick grid and plan clock from ``now``."""
        theta, vel = tuple(reading.theta_rad), tuple(reading.theta_dot_rad_s)
        self.drive = PlanState(target_rad=theta, target_vel=vel, braking_free=True)
        self.reading = reading
        self.theta_r, self.v_r = theta, vel
        self._seg_accel = (0.0,) * len(theta)
        self._servo = (theta, (0.0,) * len(theta))
        self._next_tick_end_ns = now + self.tick_ns
        self._plan0_ns = now
        self._next_decide, self._next_sample = 0, 1
        self._echoes.clear()
        self._plant_start_ns = now
        self._restarts_left = sorted(self.config.restart_at_s)
        self._stall_theta = None

    def _restart_notice(self, header: Header, address: tuple[str, int]) -> None:
        now = self.emu.now_ns()
        if self._last_notice_ns is not None and now - self._last_notice_ns < _RESTART_NOTICE_GAP_NS:
            self.counters["restart_notices_withheld"] += 1
            return
        self._last_notice_ns = now
        self._notice_seq += 1
        self._send(None, Kind.RESTART, Restart(boot_id=self.boot_id, seen_seq=header.seq), address,
                   key=self._hello_key, session=header.session, seq=self._notice_seq)
        self.counters["restart_notices"] += 1

    # --- ticks ---------------------------------------------------------------------------------

    def tick_if_due(self) -> None:
        """Run the tick that is due (skipping, and counting, any the process missed)."""
        now = self.emu.now_ns()
        if self.gap_until_ns is not None and now >= self.gap_until_ns:
            self._end_gap()
        if self.drive is None or now < self._next_tick_end_ns:
            return
        due = (now - self._next_tick_end_ns) // self.tick_ns + 1
        if due > 1:
            self._skip_ticks(due - 1)
        end = self._next_tick_end_ns
        self._next_tick_end_ns += self.tick_ns
        self._tick(end - self.tick_ns, end)

    def _skip_ticks(self, n: int) -> None:
        """``n`` ticks the driver missed: not run; the robot's servo holds its last setpoint meanwhile."""
        self.counters["missed_ticks"] += n
        if self.session is not None:
            self.session.missed_ticks += n
        held = min(n, _MAX_HELD_TICKS)
        if held < n:
            self.counters["tick_overruns"] += 1
        assert self._servo is not None
        theta, _ = self._servo
        zeros = (0.0,) * len(theta)
        for _ in range(held):
            if not self._step_plant(theta, zeros):
                break
        self._next_tick_end_ns += n * self.tick_ns

    def _step_plant(self, theta, vel) -> bool:
        try:
            self.reading = self.emu.plant.step(theta, vel)
        except PlantError as exc:  # the robot stops: no more ticks, no STATEs; the adapter's watchdog trips
            self.counters["plant_errors"] += 1
            log.error("plant failed, the robot stops: %s", exc)
            self.drive = None
            if self.session is not None:
                self.session.open = False
            return False
        return True

    def _boundary_ns(self, n: int) -> int:
        return self._plan0_ns + n * _PLAN_STEP_NS

    def _tick(self, start: int, end: int) -> None:
        """One tick [start, end] ns: decide every boundary before its end, move the reference, step the
        plant, and send the STATE of the newest boundary it reached."""
        t = start
        while self._boundary_ns(self._next_decide) < end:
            boundary = self._boundary_ns(self._next_decide)
            split = max(boundary, t)
            if split > t:
                self.theta_r, self.v_r = move_reference(self.theta_r, self.v_r, self._seg_accel, (split - t) / 1e9)
                t = split
            self._decide(self._next_decide, on_time=boundary >= start)
            self._next_decide += 1
        self.theta_r, self.v_r = move_reference(self.theta_r, self.v_r, self._seg_accel, (end - t) / 1e9)
        theta, vel = self._servo_target(end)
        if not self._step_plant(theta, vel):
            return
        self._servo = (theta, vel)
        self.counters["ticks"] += 1
        if end >= self._boundary_ns(self._next_sample):
            n = (end - self._plan0_ns) // _PLAN_STEP_NS
            self._next_sample = n + 1
            s = self.session
            if s is not None and s.open and self.gap_until_ns is None:
                self._send_state(s, tick=n - s.tick_base, lag_ns=end - self._boundary_ns(n),
                                 echo=self._echoes.get(n - 1, self._current_echo()))
        if self._restarts_left and end - self._plant_start_ns >= self._restarts_left[0] * 1e9:
            self._restarts_left.pop(0)
            self._simulated_restart(end)

    def _decide(self, n: int, *, on_time: bool) -> None:
        """The decision at plan-clock boundary ``n``: the step target for boundary n + 1 and the
        reference's acceleration toward it. ``on_time``: the reference has been moved to the
        boundary (not a decision caught up after missed ticks)."""
        d = self.drive
        assert d is not None
        if on_time:
            # on time, the reference has just reached the previous step target: remove the rounding
            # residue (without it a held reference would keep a velocity of ~1e-12 rad/s for ever)
            self.theta_r, self.v_r = snap_to_target(self.theta_r, self.v_r, d.target_rad, d.target_vel)
        if d.pending is None and self.session is not None:
            self.session.missed_commands += 1
        decide_step(d, self.counters, _PLAN_STEP_S, self.config.brake_decel_rad_s2)
        a_max = d.plan.brake_decel if d.plan is not None else self.config.brake_decel_rad_s2
        self._seg_accel, clamped = segment_accel(self.theta_r, self.v_r, d.target_rad, _PLAN_STEP_S, a_max)
        if clamped:
            self.counters["interp_clamps"] += 1
            if self.session is not None:
                self.session.interp_clamps += 1
        self._echoes[n] = self._current_echo()
        self._echoes.pop(n - _ECHOES_KEPT, None)

    def _current_echo(self) -> _Echo:
        d = self.drive
        assert d is not None
        return _Echo(d.applied_step, d.point, d.cmd_seq, d.cmd_stamp_ns)

    def _servo_target(self, end: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """The reference sent to the plant, with a stalled motor frozen where it is."""
        theta, vel = self.theta_r, self.v_r
        i, at = self._stall_index, self.config.stall_at_s
        if i is None or at is None:
            return theta, vel
        if self._stall_theta is None:
            if end - self._plant_start_ns < at * 1e9 - 1e-3:
                return theta, vel
            assert self.reading is not None
            self._stall_theta = self.reading.theta_rad[i]
            base = self.session.tick_base if self.session is not None else 0
            first = max(self._next_sample, (end - self._plan0_ns) // _PLAN_STEP_NS)
            self.emu.stall_injected(tick=first - base, applied_step=self.drive.applied_step if self.drive else -1,
                                    theta=self._stall_theta)
        return theta[:i] + (self._stall_theta,) + theta[i + 1:], vel[:i] + (0.0,) + vel[i + 1:]

    def _send_state(self, s: SessionV3, *, tick: int, lag_ns: int, echo: _Echo) -> None:
        r = self.reading
        assert r is not None
        holding = self.emu.now_ns() - s.last_cmd_ns > self.config.hold_after_s * 1e9
        flags = (Flag.TRUTH_VALID if r.truth else Flag.NONE) | (Flag.HOLDING if holding else Flag.NONE)
        state = State(cmd_seq=echo.cmd_seq, cmd_stamp_ns=echo.cmd_stamp_ns, tick=tick, t_s=tick * _PLAN_STEP_S,
                      theta_rad=r.theta_rad, theta_dot_rad_s=r.theta_dot_rad_s, tau_mnm=r.tau_mnm,
                      q_rad=r.q_rad if r.truth else (0.0,) * len(r.q_rad),
                      tip_m=r.tip_m if r.truth else (0.0,) * len(r.tip_m), rejected=r.rejected, clamped=r.clamped,
                      applied_step=echo.applied_step, applied_point=echo.applied_point, sample_lag_ns=lag_ns,
                      missed_commands=s.missed_commands, interp_clamps=s.interp_clamps,
                      missed_ticks=s.missed_ticks)
        self._send(s, Kind.STATE, state, s.peer, key=s.key, flags=flags)
        self.counters["states_sent"] += 1

    # --- simulated driver restart --------------------------------------------------------------

    def _simulated_restart(self, now: int) -> None:
        """The driver process restarts: it forgets everything; the robot's drive goes on with the plan."""
        self.counters["restarts"] += 1
        gap_ns = int(round(self.config.restart_gap_ms * 1e6))
        log.warning("simulated driver restart at %.3f s of session time: socket closed for %.0f ms",
                    (now - self._plant_start_ns) / 1e9, self.config.restart_gap_ms)
        self.session = self.pending = None
        self._nonces.clear()
        self._nonce_set.clear()
        self.boot_id = os.urandom(BOOT_ID_BYTES)
        self._notice_seq, self._last_notice_ns = 0, None
        if self.drive is not None:
            self.drive.pending = None  # a command received but not yet applied is lost with the process
        self.emu.close_socket_for_restart()
        self.gap_until_ns = now + gap_ns

    def _end_gap(self) -> None:
        """The new driver process: socket open again, no plan: braking from the measured state."""
        self.gap_until_ns = None
        self.emu.reopen_socket_after_restart()
        d, r = self.drive, self.reading
        if d is None or r is None:
            return
        theta, vel = tuple(r.theta_rad), tuple(r.theta_dot_rad_s)
        fresh = PlanState(target_rad=theta, target_vel=vel, braking_free=True)
        self.drive = fresh
        self._echoes.clear()
        self.theta_r, self.v_r = theta, vel
        own = self.config.brake_decel_rad_s2
        target, _ = brake_step(theta, vel, own, _PLAN_STEP_S)
        self._seg_accel, _ = segment_accel(theta, vel, target, _PLAN_STEP_S, own)
        log.info("driver back after its restart: braking from the measured state")

"""The robot emulator's version-3 driver: handshake, sessions, STATEs, RESTART notices and simulated
driver restarts (:class:`DriverV3`; :class:`cosim.hil.emulator.RobotEmulator` runs it with
``protocol=3`` and keeps the socket, the fault channels and the counters; the robot's motion on
its tick is :class:`cosim.hil.robot_motion.RobotMotion`).

What it does (``docs/hil-protocol.md``, version 3):

- A HELLO (step_s 0.01) earns a WELCOME (tick_ns, boot_id) and a *pending* session; nothing else
  changes. Only the latest pending session is kept; a resent HELLO gets the same WELCOME again.
  Another step_s gets a WELCOME with REFUSED (reason 1).
- The pending session's first authentic COMMAND makes it current: the previous session ends; the
  plant restarts at theta0 with the HELLO's parameters unless the HELLO has RESUME (a plant that
  never started starts anyway); a STATE tick 0 answers. A switch with RESUME keeps the plan
  being followed and its plan clock.
- Once the plant has started the robot ticks every ``tick_ms`` for ever (sessions or not); the
  current session gets one STATE per plan step (tick = plan steps since it became current, with
  sample_lag_ns and its share of the robot's missed_commands, interp_clamps, missed_ticks).
  BYE only stops the STATEs: the plan is followed and braked past its end.
- A COMMAND or BYE of a session it does not know gets a RESTART notice (at most one per 50 ms).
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
from cosim.hil.errors import PlantError
from cosim.hil.protocol import (BOOT_ID_BYTES, VERSION_3, Command, DropReason, Flag, Header, Hello, Kind,
                                Message, ProtocolError, RefuseReason, Restart, State, Welcome, decode, encode)
from cosim.hil.robot_motion import PLAN_STEP_S, Echo, RobotMotion, Sample

if TYPE_CHECKING:  # the emulator imports this module
    from cosim.hil.emulator import RobotEmulator

log = logging.getLogger("cosim.hil.emulator")

__all__ = ["DriverV3", "SessionV3"]

_RESTART_NOTICE_GAP_NS = 50_000_000   # at most one RESTART notice per 50 ms
_REMEMBERED_NONCES = 4096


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
    #: the robot's (missed_commands, interp_clamps, missed_ticks) when it became current: its STATEs
    #: report what came since
    counts_base: tuple[int, int, int] = (0, 0, 0)

    @property
    def resume(self) -> bool:
        return bool(self.hello_flags & Flag.RESUME)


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
        self.motion = RobotMotion(emu.plant, self.counters, tick_ns=self.tick_ns,
                                  own_brake_decel=self.config.brake_decel_rad_s2, stall_index=emu.stall_index,
                                  stall_at_s=self.config.stall_at_s, stall=self._stall_injected)
        self._restarts_left: list[float] = []
        self.gap_until_ns: int | None = None

    def set_psk(self, psk: bytes) -> None:
        """The pre-shared key the emulator bound with (its v3 hello key follows)."""
        self._psk = psk
        self._hello_key = keys.hello_key(psk, version=VERSION_3)

    # --- clock ---------------------------------------------------------------------------------

    def next_event_ns(self) -> int | None:
        """When the driver next has something to do (a tick's end, the end of a restart gap)."""
        events = []
        if self.motion.drive is not None:
            events.append(self.motion.next_tick_end_ns)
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
        if not math.isclose(hello.step_s, PLAN_STEP_S, rel_tol=1e-9):
            self.counters["hello_refused"] += 1
            log.error("HELLO from %s:%d refused: step_s %r, the plan clock of protocol 3 is %r s", *peer,
                      hello.step_s, PLAN_STEP_S)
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
        if not current and not self._promote(s):
            return
        if self.motion.drive is None:  # the plant failed: the robot is gone
            self._drop(DropReason.STRAY)
            return
        s.newest_rx_seq, s.newest_step, s.last_cmd_ns = seq, command.cmd_step, self.emu.now_ns()
        self.motion.receive(command, hold=bool(header.flags & Flag.HOLD), seq=seq, stamp_ns=header.stamp_ns,
                            foreign=foreign)
        if not current:
            self._send_state(s, tick=0, lag_ns=0, echo=self.motion.current_echo())

    def _promote(self, s: SessionV3) -> bool:
        """Make the pending session ``s`` current; False when the plant could not restart."""
        m = self.motion
        restart_plant = m.drive is None or not s.resume
        if restart_plant:
            try:
                reading = self.emu.plant.start(s.hello)
            except PlantError as exc:
                self.counters["hello_refused"] += 1
                log.error("session %08x from %s:%d not opened: %s", s.session, *s.peer, exc)
                self.pending = None
                return False
            # the plan clock starts once the plant is there (an FMU takes its time)
            m.restart(reading, self.emu.now_ns())
            self._restarts_left = sorted(self.config.restart_at_s)
        else:
            s.tick_base = m.next_sample - 1
        s.counts_base = (m.missed_commands, m.interp_clamps, m.missed_ticks)
        if self.session is not None:
            log.info("session %08x ends: session %08x took over", self.session.session, s.session)
        self.session, self.pending = s, None
        s.last_cmd_ns = self.emu.now_ns()
        self.counters["sessions"] += 1
        log.info("session %08x opened by %s:%d (%s)", s.session, *s.peer,
                 "plant restarted" if restart_plant else "resumed, plant kept")
        return True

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
        """Run the robot's tick that is due; send the STATE of the plan step it sampled."""
        now = self.emu.now_ns()
        if self.gap_until_ns is not None and now >= self.gap_until_ns:
            self._end_gap()
        s = self.session

        def send(sample: Sample) -> None:
            if s is not None and s.open and self.gap_until_ns is None:
                self._send_state(s, tick=sample.boundary - s.tick_base, lag_ns=sample.lag_ns, echo=sample.echo)

        ran = self.motion.tick_if_due(now, on_sample=send, before_tick=self.emu.release_due)
        if ran is None:
            if self.motion.drive is None and self.session is not None:  # the plant failed
                self.session.open = False
            return
        end, _ = ran
        if self._restarts_left and end - self.motion.start_ns >= self._restarts_left[0] * 1e9:
            self._restarts_left.pop(0)
            self._simulated_restart(end)

    def _stall_injected(self, boundary: int, applied_step: int, theta: float) -> None:
        tick = boundary - (self.session.tick_base if self.session is not None else 0)
        self.emu.stall_injected(tick=tick, applied_step=applied_step)
        log.warning("stall injected: motor %s frozen at %.6g rad from tick %d", self.config.stall_motor, theta, tick)

    def _send_state(self, s: SessionV3, *, tick: int, lag_ns: int, echo: Echo) -> None:
        m = self.motion
        r = m.reading
        assert r is not None
        holding = self.emu.now_ns() - s.last_cmd_ns > self.config.hold_after_s * 1e9
        flags = (Flag.TRUTH_VALID if r.truth else Flag.NONE) | (Flag.HOLDING if holding else Flag.NONE)
        base = s.counts_base
        state = State(cmd_seq=echo.cmd_seq, cmd_stamp_ns=echo.cmd_stamp_ns, tick=tick, t_s=tick * PLAN_STEP_S,
                      theta_rad=r.theta_rad, theta_dot_rad_s=r.theta_dot_rad_s, tau_mnm=r.tau_mnm,
                      q_rad=r.q_rad if r.truth else (0.0,) * len(r.q_rad),
                      tip_m=r.tip_m if r.truth else (0.0,) * len(r.tip_m), rejected=r.rejected, clamped=r.clamped,
                      applied_step=echo.applied_step, applied_point=echo.applied_point, sample_lag_ns=lag_ns,
                      missed_commands=m.missed_commands - base[0], interp_clamps=m.interp_clamps - base[1],
                      missed_ticks=m.missed_ticks - base[2])
        self._send(s, Kind.STATE, state, s.peer, key=s.key, flags=flags)
        self.counters["states_sent"] += 1

    # --- simulated driver restart --------------------------------------------------------------

    def _simulated_restart(self, now: int) -> None:
        """The driver process restarts: it forgets everything; the robot's drive goes on with the plan."""
        self.counters["restarts"] += 1
        gap_ns = int(round(self.config.restart_gap_ms * 1e6))
        log.warning("simulated driver restart at %.3f s of session time: socket closed for %.0f ms",
                    (now - self.motion.start_ns) / 1e9, self.config.restart_gap_ms)
        self.session = self.pending = None
        self._nonces.clear()
        self._nonce_set.clear()
        self.boot_id = os.urandom(BOOT_ID_BYTES)
        self._notice_seq, self._last_notice_ns = 0, None
        if self.motion.drive is not None:
            self.motion.drive.pending = None  # a command received but not yet applied is lost with the process
        self.emu.close_socket_for_restart()
        self.gap_until_ns = now + gap_ns

    def _end_gap(self) -> None:
        """The new driver process: socket open again, no plan: braking from the measured state."""
        self.gap_until_ns = None
        self.emu.reopen_socket_after_restart()
        self.motion.forget_plan()
        log.info("driver back after its restart: braking from the measured state")

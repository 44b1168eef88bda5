"""A conformance checker for HIL robot drivers (protocol version 3), usable on real hardware.

:func:`check_driver` acts as the adapter side (its own small UDP loop on :mod:`cosim.hil.protocol`)
and drives a running driver through the obligations of ``docs/hil-protocol.md``, section "The
driver's obligations", one check per obligation (Gymnasium's ``check_env`` is the model). Each
check gives a :class:`CheckResult`: passed or not, what was expected and what was seen.
``python -m cosim hil-check`` is the command line around it.

The robot moves during the check. Every plan it is sent stays within :data:`MAX_EXCURSION_RAD`
of the position the robot reports at the start, below :data:`MAX_SPEED_RAD_S`, with
constant-acceleration segments of at most :data:`PLAN_ACCEL_RAD_S2` and braking at
:data:`BRAKE_DECEL_RAD_S2`; the plans are built and checked against those bounds before any is
sent (:func:`swing`).

The run, in order (later checks need a session, so a failed handshake marks them not run):
handshake (``welcome``, ``tick_range``, ``hello_resend``, ``no_state_before_command``,
``first_state``), ``refuse_step``, ``state_timing``, ``hello_replay``, a streamed plan
(``plan_entry``, ``following``), commands stopped (``missed_commands``, ``braking``, with
``duplicate_command``, ``late_seq`` and ``late_step`` injected meanwhile), ``wrong_tag``,
``hold``, ``restart_notice``, ``bye``, ``counters`` and, when asked, ``restart`` (the user
restarts the driver when prompted).
"""

from __future__ import annotations

import collections
import logging
import math
import os
import select
import socket
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

from cosim.hil import keys
from cosim.hil.errors import HilConfigError, HilError
from cosim.hil.protocol import (MAX_SIZE, VERSION_3, Bye, Command, DropReason, Flag, Header, Hello, Kind, Message,
                                Point, ProtocolError, RefuseReason, Restart, State, Welcome, brake_step, decode,
                                encode)
from cosim.hil.spec import DEFAULT_PORT
from plant_models import plant_spec
from plant_models.contract import PLAN_POINTS
from plant_models.params import MOTOR_NAMES

log = logging.getLogger(__name__)

__all__ = ["BRAKE_DECEL_RAD_S2", "CHECK_NAMES", "CheckResult", "CheckerConfig", "ConformanceError",
           "MAX_EXCURSION_RAD", "MAX_SPEED_RAD_S", "check_driver", "swing"]

#: No plan moves a motor further than this from where the robot stood at the start, rad.
MAX_EXCURSION_RAD = 0.05
#: No plan is faster than this, rad/s.
MAX_SPEED_RAD_S = 1.0
#: The plans' largest acceleration, rad/s².
PLAN_ACCEL_RAD_S2 = 4.0
#: The plans' braking deceleration (COMMAND brake_decel), rad/s².
BRAKE_DECEL_RAD_S2 = 10.0
#: The plan clock's period, s (HELLO step_s).
PLAN_STEP_S = 0.01
#: The driver ticks an adapter accepts, ns.
TICK_NS_RANGE = (1_000_000, 10_000_000)
#: Every check, in the order the run reports them.
CHECK_NAMES = ("welcome", "tick_range", "hello_resend", "no_state_before_command", "first_state", "refuse_step",
               "state_timing", "hello_replay", "plan_entry", "following", "missed_commands", "braking",
               "duplicate_command", "late_seq", "late_step", "wrong_tag", "hold", "restart_notice", "bye",
               "counters", "restart")

_SWING_PERIOD_STEPS = 40   # one swing of the test motion: 0.4 s
_REST_SPEED_RAD_S = 0.02   # "at rest": every motor's measured speed below this
_QUIET_AFTER_WELCOME_S = 0.15
_BYE_GRACE_S = 0.05        # STATEs already in flight when the BYE was sent
_RESTART_NOTICE_GAP_S = 0.05
_FOLLOW_TOLERANCE = 0.2    # following: RMS error at most this share of the planned motion's range (+ 0.5 mrad)
_RECV_BYTES = MAX_SIZE + 1024
#: A plan answering a STATE is labelled for the plan step after next: when a STATE of boundary n
#: is sent, the driver has already decided the segment after n (at the first tick past n), so
#: the next decision it can still use a plan for is the one after boundary n+1.
_LEAD = 2
_N = len(MOTOR_NAMES)


class ConformanceError(HilError):
    """The checker itself cannot run (its socket, or a plan that would leave the safe bounds)."""


@dataclass(frozen=True)
class CheckResult:
    """One obligation's verdict: ``expected`` and ``got`` say what was required and what was seen."""

    name: str
    passed: bool
    expected: str
    got: str

    def line(self) -> str:
        """``PASS name`` or ``FAIL name: expected ..., got ...``."""
        return f"PASS {self.name}" if self.passed else f"FAIL {self.name}: expected {self.expected}, got {self.got}"

    def as_dict(self) -> dict[str, object]:
        return {"name": self.name, "passed": self.passed, "expected": self.expected, "got": self.got}


@dataclass(frozen=True, kw_only=True)
class CheckerConfig:
    """Where the driver is and how long to wait.

    Attributes:
        host: the driver's IPv4 address or host name.
        port: its UDP port.
        psk: the pre-shared key (:func:`cosim.hil.keys.load_key`); None: no key (loopback only).
        timeout_s: the longest wait for any one answer of the driver, s.
        restart_check: also run the ``restart`` check (the user restarts the driver when prompted).
        restart_wait_s: how long the ``restart`` check waits for the restarted driver, s.
    """

    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    psk: bytes | None = None
    timeout_s: float = 2.0
    restart_check: bool = False
    restart_wait_s: float = 60.0

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host.strip():
            raise HilConfigError(f"host: expected an IPv4 address or host name, got {self.host!r}")
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 1 <= self.port <= 65535:
            raise HilConfigError(f"port: expected an integer 1..65535, got {self.port!r}")
        for name in ("timeout_s", "restart_wait_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value)
                                               and 0.1 <= value <= 3600):
                raise HilConfigError(f"{name}: expected 0.1..3600 s, got {value!r}")
        if self.psk is not None and not (isinstance(self.psk, bytes) and len(self.psk) >= 16):
            raise HilConfigError(f"psk: expected at least 16 bytes or None, got {type(self.psk).__name__}")

    def __repr__(self) -> str:  # never print the key
        return (f"CheckerConfig(host={self.host!r}, port={self.port}, key={'yes' if self.psk else 'none'}, "
                f"timeout_s={self.timeout_s}, restart_check={self.restart_check})")


Motion = list[tuple[tuple[float, ...], tuple[float, ...]]]


def swing(theta_start_rad: Sequence[float], direction: Sequence[float], steps: int, *,
          origin_rad: Sequence[float] | None = None) -> Motion:
    """A gentle test motion: (theta (5, rad), theta_dot (5, rad/s)) at the end of plan steps 0..steps.

    Starts at rest at ``theta_start_rad`` and swings by constant-acceleration segments
    (a_k = ±PLAN_ACCEL_RAD_S2·cos(2π(k + ½)/40): a swing that does not drift; the sign per motor from ``direction``), exactly as the
    controller's plans are built: θ_{k+1} = θ_k + v_k·T + ½a_k·T², v_{k+1} = v_k + a_k·T.

    Raises ConformanceError if a point, or braking to rest from one, would leave
    ±MAX_EXCURSION_RAD around ``origin_rad`` (default the start) or exceed MAX_SPEED_RAD_S.
    """
    origin = tuple(theta_start_rad if origin_rad is None else origin_rad)
    theta, v = list(map(float, theta_start_rad)), [0.0] * _N
    out: Motion = [(tuple(theta), tuple(v))]
    for k in range(steps):
        a = [PLAN_ACCEL_RAD_S2 * math.cos(2 * math.pi * (k + 0.5) / _SWING_PERIOD_STEPS) * (1.0 if d >= 0 else -1.0)
             for d in direction]
        theta = [th + vi * PLAN_STEP_S + 0.5 * ai * PLAN_STEP_S ** 2 for th, vi, ai in zip(theta, v, a)]
        v = [vi + ai * PLAN_STEP_S for vi, ai in zip(v, a)]
        out.append((tuple(theta), tuple(v)))
    for th, vel in out:
        rest = _rest_of(th, vel)
        for m in range(_N):
            if abs(vel[m]) > MAX_SPEED_RAD_S or max(abs(th[m] - origin[m]), abs(rest[m] - origin[m])) > MAX_EXCURSION_RAD:
                raise ConformanceError(f"test motion: motor {MOTOR_NAMES[m]} would reach {th[m]:.4f} rad "
                                       f"(rest {rest[m]:.4f}), {vel[m]:.3f} rad/s; expected within "
                                       f"±{MAX_EXCURSION_RAD} rad of {origin[m]:.4f} and {MAX_SPEED_RAD_S} rad/s")
    return out


def _rest_of(theta: Sequence[float], v: Sequence[float]) -> tuple[float, ...]:
    """Where the braking law brings (theta, v) to rest at BRAKE_DECEL_RAD_S2."""
    th, vel = tuple(theta), tuple(v)
    for _ in range(10_000):
        if not any(vel):
            break
        th, vel = brake_step(th, vel, BRAKE_DECEL_RAD_S2, PLAN_STEP_S)
    return th


def _toward(origin: Sequence[float], here: Sequence[float]) -> tuple[float, ...]:
    """Per motor +1 or -1: the swing direction that keeps the motion nearest the start."""
    return tuple(1.0 if o >= h else -1.0 for o, h in zip(origin, here))


def _rest_plan(theta: Sequence[float]) -> tuple[Point, ...]:
    return tuple(Point(theta_rad=tuple(theta), theta_dot_rad_s=(0.0,) * _N) for _ in range(PLAN_POINTS))


def _plan(motion: Motion, r: int) -> tuple[Point, ...]:
    """Points r .. r+16 of ``motion`` (the end of the motion repeated: it is at the last point)."""
    pts = [motion[min(r + j, len(motion) - 1)] for j in range(PLAN_POINTS)]
    return tuple(Point(theta_rad=th, theta_dot_rad_s=v) for th, v in pts)


def _new_session_id() -> int:
    while True:
        value = int.from_bytes(os.urandom(4), "little")
        if value:
            return value


@dataclass
class _Session:
    """One session the checker offers: its keys, its own seq, what the driver sent in it."""

    id: int
    nonce_a: bytes
    seq: int = 0
    key: bytes | None = None
    welcomes: list[tuple[int, Header, Welcome]] = field(default_factory=list)
    states: list[tuple[int, Header, State]] = field(default_factory=list)
    sent: dict[int, int] = field(default_factory=dict)  # COMMAND seq -> stamp_ns


@dataclass(frozen=True)
class _Rx:
    arrival_ns: int
    message: Message


class _Probe:
    """The checker's adapter side: one UDP socket, the sessions it offered, everything received."""

    def __init__(self, config: CheckerConfig) -> None:
        try:
            infos = socket.getaddrinfo(config.host, config.port, socket.AF_INET, socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise ConformanceError(f"host {config.host!r}: cannot resolve it to an IPv4 address: {exc}") from exc
        self.peer = infos[0][4][:2]
        loopback = keys.is_loopback(self.peer[0])
        self.psk = keys.require_key_or_loopback(config.psk, local="127.0.0.1" if loopback else "0.0.0.0",
                                                remote=self.peer[0], who="hil-check --key-file")
        self.hello_key = keys.hello_key(self.psk, version=VERSION_3)
        self.sessions: dict[int, _Session] = {}
        self.restarts: list[tuple[int, Header, Restart]] = []
        self.dropped: collections.Counter[str] = collections.Counter()
        self.other: list[_Rx] = []
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind(("127.0.0.1" if loopback else "", 0))
        except OSError as exc:
            self._sock.close()
            raise ConformanceError(f"cannot open a UDP socket for {config.host}:{config.port}: {exc}") from exc
        self._sock.setblocking(False)

    def close(self) -> None:
        self._sock.close()

    # --- sending --------------------------------------------------------------------------------

    def session(self) -> _Session:
        s = _Session(id=_new_session_id(), nonce_a=keys.new_nonce())
        self.sessions[s.id] = s
        return s

    def send(self, data: bytes) -> None:
        try:
            self._sock.sendto(data, self.peer)
        except OSError as exc:  # the driver's port may be closed (a restart); the checks see the silence
            log.debug("hil-check send failed: %s", exc)

    def _header(self, s: _Session, kind: Kind, flags: Flag, seq: int | None) -> Header:
        if seq is None:
            s.seq += 1
            seq = s.seq
        return Header(kind=kind, session=s.id, seq=seq, stamp_ns=time.monotonic_ns(), flags=flags, version=VERSION_3)

    def hello(self, s: _Session, *, step_s: float = PLAN_STEP_S, resume: bool = False) -> bytes:
        values = plant_spec.start_values()
        hello = Hello(step_s=step_s, noise_seed=int(values["noise_seed"]), tau_noise_scale=values["tau_noise_scale"],
                      friction_scale=values["friction_scale"], backlash_scale=values["backlash_scale"],
                      stiffness_scale=values["stiffness_scale"],
                      theta0_rad=tuple(float(values[f"theta0_{m}"]) for m in MOTOR_NAMES), nonce=s.nonce_a)
        data = encode(self._header(s, Kind.HELLO, Flag.RESUME if resume else Flag.NONE, None), hello, self.hello_key)
        self.send(data)
        return data

    def command(self, s: _Session, cmd_step: int, points: Sequence[Point] | None, *, hold: bool = False,
                seq: int | None = None, key: bytes | None = None, corrupt: bool = False) -> tuple[int, int, bytes]:
        """Send a COMMAND; returns (seq, stamp_ns, datagram). ``corrupt``: flip the tag's last bit."""
        if hold or not points:
            points = (Point(theta_rad=(0.0,) * _N, theta_dot_rad_s=(0.0,) * _N),)
        header = self._header(s, Kind.COMMAND, Flag.HOLD if hold else Flag.NONE, seq)
        key = key if key is not None else s.key
        assert key is not None
        data = encode(header, Command(cmd_step=cmd_step, t_s=cmd_step * PLAN_STEP_S, brake_decel=BRAKE_DECEL_RAD_S2,
                                      points=tuple(points)), key)
        if corrupt:
            data = data[:-1] + bytes([data[-1] ^ 1])
        else:
            s.sent[header.seq] = header.stamp_ns
        self.send(data)
        return header.seq, header.stamp_ns, data

    def bye(self, s: _Session) -> None:
        assert s.key is not None
        self.send(encode(self._header(s, Kind.BYE, Flag.NONE, None), Bye(), s.key))

    # --- receiving ------------------------------------------------------------------------------

    def _key_for(self, header: Header) -> bytes | None:
        if header.kind in (Kind.WELCOME, Kind.RESTART):
            return self.hello_key
        s = self.sessions.get(header.session)
        return s.key if s is not None else None

    def poll(self, until_ns: int, *, first: bool = False) -> list[_Rx]:
        """Receive until ``until_ns`` (at least once, without waiting, when it has passed); with
        ``first``, return as soon as a batch of valid datagrams has been read."""
        got: list[_Rx] = []
        while True:
            wait_s = max(0.0, (until_ns - time.monotonic_ns()) / 1e9)
            try:
                ready, _, _ = select.select([self._sock], [], [], wait_s)
            except InterruptedError:
                continue
            if not ready:
                return got
            while True:
                try:
                    data, _address = self._sock.recvfrom(_RECV_BYTES)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError as exc:  # ICMP port unreachable of an earlier send: the driver is away
                    log.debug("hil-check receive failed: %s", exc)
                    break
                rx = self._accept(data)
                if rx is not None:
                    got.append(rx)
            if (first and got) or time.monotonic_ns() >= until_ns:
                return got

    def _accept(self, data: bytes) -> _Rx | None:
        now = time.monotonic_ns()
        try:
            message = decode(data, self._key_for, accept=(Kind.STATE, Kind.WELCOME, Kind.RESTART),
                             versions=(VERSION_3,))
        except ProtocolError as exc:
            self.dropped[exc.reason.value] += 1
            return None
        header, payload = message.header, message.payload
        s = self.sessions.get(header.session)
        if isinstance(payload, Welcome) and s is not None:
            if payload.nonce_a != s.nonce_a:
                self.dropped[DropReason.REPLAYED.value] += 1
                return None
            s.welcomes.append((now, header, payload))
            if s.key is None and not header.flags & Flag.REFUSED:
                s.key = keys.session_key(self.psk, s.id, s.nonce_a, payload.nonce_r, version=VERSION_3)
        elif isinstance(payload, State) and s is not None:
            s.states.append((now, header, payload))
        elif isinstance(payload, Restart):
            self.restarts.append((now, header, payload))
        else:
            self.other.append(_Rx(now, message))
        return _Rx(now, message)

    def wait(self, predicate: Callable[[_Rx], bool], timeout_s: float) -> _Rx | None:
        """The first datagram received within ``timeout_s`` for which ``predicate`` is true."""
        deadline = time.monotonic_ns() + int(timeout_s * 1e9)
        while True:
            for rx in self.poll(deadline, first=True):
                if predicate(rx):
                    return rx
            if time.monotonic_ns() >= deadline:
                return None

    def next_state(self, s: _Session, timeout_s: float) -> tuple[int, Header, State] | None:
        n = len(s.states)
        rx = self.wait(lambda _rx: len(s.states) > n, timeout_s)
        return s.states[n] if rx is not None else None

    def idle(self, seconds: float) -> None:
        self.poll(time.monotonic_ns() + int(seconds * 1e9))


def _fmt(values: Sequence[float]) -> str:
    return "(" + ", ".join(f"{v:.4g}" for v in values) + ")"


def _pass(name: str, expected: str, got: str = "as expected") -> CheckResult:
    return CheckResult(name, True, expected, got)


def _fail(name: str, expected: str, got: str) -> CheckResult:
    return CheckResult(name, False, expected, got)


def _counts_per_step(states: Sequence[State], field_name: str) -> str | None:
    """None if ``field_name`` grows by one per plan step over ``states``, or a description of where
    it does not. A band of one is allowed: a driver whose tick does not divide 10 ms may count a
    plan step's decision in the STATE sampled just after its boundary or in the next one."""
    offsets = [getattr(st, field_name) - st.tick for st in states]
    if offsets and max(offsets) - min(offsets) > 1:
        i = next(k for k in range(len(offsets)) if abs(offsets[k] - offsets[0]) > 1)
        a, b = states[0], states[i]
        return f"{field_name} {getattr(a, field_name)} at tick {a.tick} then {getattr(b, field_name)} at tick {b.tick}"
    return None


def _index(state: State) -> int:
    """The plan-clock index of a STATE's echo: applied_step + applied_point."""
    return state.applied_step + state.applied_point


class _Run:
    """One run of the checks against one driver; each ``check_*`` method is one obligation."""

    def __init__(self, config: CheckerConfig, probe: _Probe, restart_prompt: Callable[[str], None] | None,
                 report: Callable[[CheckResult], None] | None) -> None:
        self.cfg, self.p = config, probe
        self.restart_prompt = restart_prompt
        self.report = report
        self.results: list[CheckResult] = []
        self.t = config.timeout_s
        self.main: _Session | None = None      # the session the checks run in
        self.earlier: _Session | None = None   # a handshake offered first and never opened
        self.boot_id = b""
        self.tick_ns = 0
        self.origin: tuple[float, ...] = ()
        self.clean_from = 0                    # index in main.states from which interp_clamps must not grow
        self.clean_to = 0

    def add(self, result: CheckResult) -> CheckResult:
        self.results.append(result)
        if self.report is not None:
            self.report(result)
        return result

    def not_run(self, names: Sequence[str], why: str) -> None:
        for name in names:
            self.add(_fail(name, "the check to run", f"not run: {why}"))

    # --- handshake ----------------------------------------------------------------------------

    def handshake(self) -> bool:
        p = self.p
        self.earlier = p.session()
        self.earlier_hello = p.hello(self.earlier)
        p.wait(lambda rx: bool(self.earlier.welcomes), self.t)
        s = self.main = p.session()
        self.main_hello = p.hello(s)
        p.wait(lambda rx: bool(s.welcomes), self.t)
        if not self.check_welcome(s):
            return False
        self.check_tick_range(s)
        self.check_hello_resend(s)
        self.check_no_state_before_command()
        return self.check_first_state(s)

    def check_welcome(self, s: _Session) -> bool:
        name = "welcome"
        expected = (f"a v3 WELCOME ({88} bytes, hello-key tag) echoing nonce_a, REFUSED clear, refuse_reason 0, "
                    f"within {self.t:g} s of HELLO")
        if not s.welcomes:
            drops = ", ".join(f"{k}={v}" for k, v in sorted(self.p.dropped.items())) or "nothing"
            return self.add(_fail(name, expected, f"no WELCOME (received and dropped: {drops}; a driver "
                                                  f"with another key answers nothing)")).passed
        _, header, w = s.welcomes[0]
        if header.flags & Flag.REFUSED or w.refuse_reason:
            return self.add(_fail(name, expected, f"REFUSED {bool(header.flags & Flag.REFUSED)}, refuse_reason "
                                                  f"{w.refuse_reason}")).passed
        if header.seq < 1:
            return self.add(_fail(name, expected + ", seq >= 1", f"seq {header.seq}")).passed
        self.boot_id, self.tick_ns = w.boot_id, w.tick_ns
        return self.add(_pass(name, expected)).passed

    def check_tick_range(self, s: _Session) -> None:
        lo, hi = TICK_NS_RANGE
        tick = s.welcomes[0][2].tick_ns
        expected = f"tick_ns in {lo}..{hi}"
        self.add(_pass("tick_range", expected, f"{tick}") if lo <= tick <= hi
                 else _fail("tick_range", expected, f"{tick}"))

    def check_hello_resend(self, s: _Session) -> None:
        name = "hello_resend"
        expected = "a resent HELLO (new seq) answered by a WELCOME with a higher seq and the same nonce_r, " \
                   "tick_ns and boot_id"
        n = len(s.welcomes)
        self.p.hello(s)
        self.p.wait(lambda rx: len(s.welcomes) > n, self.t)
        if len(s.welcomes) <= n:
            self.add(_fail(name, expected, "no answer"))
            return
        (_, h0, w0), (_, h1, w1) = s.welcomes[0], s.welcomes[n]
        same = (w1.nonce_r, w1.tick_ns, w1.boot_id) == (w0.nonce_r, w0.tick_ns, w0.boot_id)
        if h1.seq <= h0.seq or not same:
            self.add(_fail(name, expected, f"seq {h0.seq} then {h1.seq}; nonce_r "
                                           f"{'same' if w1.nonce_r == w0.nonce_r else 'changed'}, tick_ns "
                                           f"{w0.tick_ns}/{w1.tick_ns}, boot_id {w0.boot_id.hex()}/{w1.boot_id.hex()}"))
        else:
            self.add(_pass(name, expected))

    def check_no_state_before_command(self) -> None:
        self.p.idle(_QUIET_AFTER_WELCOME_S)
        early = [(s.id, len(s.states)) for s in self.p.sessions.values() if s.states]
        expected = f"no STATE in the {_QUIET_AFTER_WELCOME_S:g} s after WELCOME, before the first COMMAND"
        self.add(_fail("no_state_before_command", expected, f"STATEs {early}") if early
                 else _pass("no_state_before_command", expected))

    def check_first_state(self, s: _Session) -> bool:
        name = "first_state"
        seq, stamp, _ = self.p.command(s, 0, None, hold=True)
        expected = (f"a STATE of tick 0 answering the first COMMAND (cmd_seq {seq}) within {self.t:g} s, with "
                    f"applied_step -1 and cmd_seq 0 or {seq}; cmd_seq {seq} and its cmd_stamp_ns echoed by tick 1")
        got = self.p.next_state(s, self.t)
        if got is None:
            return self.add(_fail(name, expected, "no STATE")).passed
        st = got[2]
        if st.tick != 0 or st.applied_step != -1 or (st.cmd_seq, st.cmd_stamp_ns) not in ((0, 0), (seq, stamp)):
            return self.add(_fail(name, expected, f"tick {st.tick}, applied_step {st.applied_step}, cmd_seq "
                                                  f"{st.cmd_seq}, cmd_stamp_ns {st.cmd_stamp_ns}")).passed
        self.origin = st.theta_rad
        if st.cmd_seq != seq:
            nxt = self.p.next_state(s, self.t)
            if nxt is None or nxt[2].tick != 1 or (nxt[2].cmd_seq, nxt[2].cmd_stamp_ns) != (seq, stamp):
                seen = "no STATE" if nxt is None else (f"tick {nxt[2].tick}, cmd_seq {nxt[2].cmd_seq}, cmd_stamp_ns "
                                                       f"{nxt[2].cmd_stamp_ns}")
                return self.add(_fail(name, expected, f"then {seen}")).passed
        return self.add(_pass(name, expected)).passed

    # --- refusal, timing, replay ----------------------------------------------------------------

    def check_refuse_step(self) -> None:
        name = "refuse_step"
        expected = "a HELLO with step_s 0.02 answered by a WELCOME with REFUSED and refuse_reason 1; the " \
                   "session's STATEs go on"
        other = self.p.session()
        self.p.hello(other, step_s=0.02)
        main = self.main
        n = len(main.states)
        self.p.wait(lambda rx: bool(other.welcomes), self.t)
        self.p.idle(0.05)
        if not other.welcomes:
            self.add(_fail(name, expected, "no answer"))
            return
        _, header, w = other.welcomes[0]
        if not header.flags & Flag.REFUSED or w.refuse_reason != RefuseReason.STEP_S:
            self.add(_fail(name, expected, f"REFUSED {bool(header.flags & Flag.REFUSED)}, refuse_reason "
                                           f"{w.refuse_reason}"))
        elif len(main.states) <= n:
            self.add(_fail(name, expected, "the session's STATEs stopped"))
        else:
            self.add(_pass(name, expected))

    def check_state_timing(self, states: Sequence[tuple[int, Header, State]]) -> None:
        name = "state_timing"
        expected = ("tick +1 per STATE (more only with missed_ticks growing), t_s = tick*0.01, sample_lag_ns < "
                    "tick_ns, one STATE per 10 ms on average (9..11 ms)")
        problems = []
        for (_, _, a), (_, _, b) in zip(states, states[1:]):
            d = b.tick - a.tick
            if d < 1 or (d > 1 and b.missed_ticks <= a.missed_ticks):
                problems.append(f"tick {a.tick} -> {b.tick} with missed_ticks {a.missed_ticks} -> {b.missed_ticks}")
        for _, _, st in states:
            if abs(st.t_s - st.tick * PLAN_STEP_S) > 1e-9:
                problems.append(f"tick {st.tick} with t_s {st.t_s!r}")
            if st.sample_lag_ns >= max(self.tick_ns, 1):
                problems.append(f"tick {st.tick} with sample_lag_ns {st.sample_lag_ns} >= tick_ns {self.tick_ns}")
        if len(states) >= 2:
            span_ms = (states[-1][0] - states[0][0]) / 1e6
            ticks = states[-1][2].tick - states[0][2].tick
            period = span_ms / ticks if ticks else math.inf
            if not 9.0 <= period <= 11.0:
                problems.append(f"{period:.2f} ms per plan step over {span_ms:.0f} ms")
        else:
            problems.append(f"{len(states)} STATEs")
        self.add(_fail(name, expected, "; ".join(problems[:3])) if problems else _pass(name, expected))

    def check_hello_replay(self) -> None:
        name = "hello_replay"
        expected = ("recorded HELLOs (an earlier handshake's and the session's own) replayed earn at most a "
                    "WELCOME each; the session's STATEs go on and its next COMMAND is applied")
        main, earlier = self.main, self.earlier
        n_states, n_earlier = len(main.states), len(earlier.states)
        before = {sid: len(s.welcomes) for sid, s in self.p.sessions.items()}
        restarts = len(self.p.restarts)
        self.p.send(self.earlier_hello)
        self.p.send(self.main_hello)
        self.p.idle(0.1)
        seq, stamp, _ = self.p.command(main, 0, None, hold=True)
        applied = self.p.wait(lambda rx: bool(main.states) and main.states[-1][2].cmd_seq == seq, self.t)
        self.p.idle(0.05)
        welcomes = sum(len(s.welcomes) - before.get(sid, 0) for sid, s in self.p.sessions.items())
        new = main.states[n_states:]
        problems = []
        if welcomes > 2:
            problems.append(f"{welcomes} WELCOMEs")
        if len(earlier.states) > n_earlier:
            problems.append(f"{len(earlier.states) - n_earlier} STATEs of the replayed handshake's session")
        if len(new) < 2 or any(b[2].tick <= a[2].tick for a, b in zip(new, new[1:])) or \
                (new and new[0][2].tick <= main.states[n_states - 1][2].tick):
            problems.append("the session's STATEs did not go on " +
                            f"(ticks {[st.tick for _, _, st in main.states[max(0, n_states - 2):][:8]]})")
        if applied is None:
            problems.append(f"the next COMMAND (seq {seq}) was not applied")
        if len(self.p.restarts) > restarts:
            problems.append("a RESTART notice")
        self.add(_fail(name, expected, "; ".join(problems)) if problems else _pass(name, expected))

    # --- streaming a plan, then stopping ----------------------------------------------------------

    def stream(self, s: _Session, motion: Motion, r_last: int, *, stop_when: Callable[[int], bool] | None = None
               ) -> dict:
        """Answer each STATE with the plan for its next index (cmd_step = applied_step +
        applied_point + 1) until plan r_last was sent. Returns what was sent and seen."""
        sent: dict[int, tuple[int, int]] = {}   # cmd_step -> (seq, r)
        c0: int | None = None
        first_state = len(s.states)
        for _ in range(r_last + 40):
            got = self.p.next_state(s, self.t)
            if got is None:
                break
            label = _index(got[2]) + _LEAD
            if c0 is None:
                c0 = label
            r = label - c0
            if r > r_last or label in sent:
                if r > r_last:
                    break
                continue
            seq, _, data = self.p.command(s, label, _plan(motion, r))
            sent[label] = (seq, r)
            self.last_command = data
            if r == r_last:
                break
        return {"c0": c0 if c0 is not None else 0, "sent": sent, "from": first_state, "motion": motion}

    def check_plan_entry(self, run: dict) -> None:
        name = "plan_entry"
        expected = ("applied_step + applied_point advancing exactly with tick, applied_step one of the plans sent, "
                    "the plans entered at point 0 or 1 (>= 30 % at point 0: used at the first boundary after they "
                    "arrive), cmd_seq/cmd_stamp_ns those of the plan echoed")
        s, sent = self.main, run["sent"]
        states = [st for _, _, st in s.states[run["from"]:run["to"]]]
        entered = [st for st in states if st.applied_step in sent]
        problems = []
        if len(entered) < 10:
            problems.append(f"{len(entered)} of {len(states)} STATEs echo a plan sent "
                            f"(echoes {[(st.applied_step, st.applied_point) for st in states[:6]]})")
        for a, b in zip(entered, entered[1:]):
            if _index(b) - _index(a) != b.tick - a.tick:
                problems.append(f"echo ({a.applied_step}, {a.applied_point}) at tick {a.tick} then "
                                f"({b.applied_step}, {b.applied_point}) at tick {b.tick}")
                break
        label_of = {seq: label for label, (seq, _) in sent.items()}
        for st in entered:
            if st.cmd_seq not in s.sent or s.sent[st.cmd_seq] != st.cmd_stamp_ns:
                problems.append(f"tick {st.tick}: cmd_seq {st.cmd_seq}, cmd_stamp_ns {st.cmd_stamp_ns} not a "
                                f"COMMAND's sent")
                break
            if label_of.get(st.cmd_seq, st.applied_step) != st.applied_step:
                problems.append(f"tick {st.tick}: cmd_seq {st.cmd_seq} is the plan of cmd_step "
                                f"{label_of[st.cmd_seq]}, but the echo is ({st.applied_step}, {st.applied_point}) "
                                f"(cmd_seq must name the COMMAND applied, not the newest received)")
                break
        body = entered[1:]
        if body:
            at_zero = sum(st.applied_point == 0 for st in body) / len(body)
            worst = max(st.applied_point for st in body)
            if at_zero < 0.3 or worst > 2:
                problems.append(f"{at_zero:.0%} of STATEs at point 0, points up to {worst} while plans streamed")
        self.add(_fail(name, expected, "; ".join(problems)) if problems else _pass(name, expected))

    def check_following(self, run: dict) -> None:
        name = "following"
        motion, c0, sent = run["motion"], run["c0"], run["sent"]
        states = [st for _, _, st in self.main.states[run["from"]:run["to"]] if st.applied_step in sent]
        states = states[3:]  # after the first segments (the reference starts off the plan)
        ranges = [max(th[m] for th, _ in motion) - min(th[m] for th, _ in motion) for m in range(_N)]
        tol = [_FOLLOW_TOLERANCE * rg + 5e-4 for rg in ranges]
        expected = (f"the measured position (corrected by sample_lag_ns) within RMS {_fmt(tol)} rad of the plan "
                    f"point echoed")
        if len(states) < 5:
            self.add(_fail(name, expected, f"{len(states)} STATEs following the plan"))
            return
        sq = [0.0] * _N
        for st in states:
            r = min(_index(st) - c0, len(motion) - 1)
            lag_s = st.sample_lag_ns * 1e-9
            for m in range(_N):
                sq[m] += (st.theta_rad[m] - st.theta_dot_rad_s[m] * lag_s - motion[r][0][m]) ** 2
        rms = [math.sqrt(v / len(states)) for v in sq]
        ok = all(e <= t for e, t in zip(rms, tol))
        self.add(_pass(name, expected, f"RMS {_fmt(rms)}") if ok else _fail(name, expected, f"RMS {_fmt(rms)} rad"))

    def stopped(self, run: dict) -> dict:
        """Commands stopped after the last plan: follow the STATEs until the robot rests past the
        plan's end, injecting a duplicate, an old-seq and an old-step COMMAND meanwhile."""
        s, motion = self.main, run["motion"]
        c_last = max(run["sent"]) if run["sent"] else 0
        last_seq = run["sent"][c_last][0] if run["sent"] else 0
        start = len(s.states)
        injected: dict[str, tuple[int, int]] = {}   # name -> (index in s.states when sent, seq)
        r_last = run["sent"][c_last][1] if run["sent"] else 0
        for k in range(PLAN_POINTS + 60):
            got = self.p.next_state(s, self.t)
            if got is None:
                break
            st = got[2]
            r_next = _index(st) + _LEAD - run["c0"]
            if k in (3, 4):
                self.p.send(self.last_command)
                injected.setdefault("duplicate_command", (len(s.states), last_seq))
            elif k == 6:
                seq, _, _ = self.p.command(s, _index(st) + _LEAD, _plan(motion, r_next), seq=max(1, last_seq - 1))
                injected["late_seq"] = (len(s.states), seq)
            elif k == 9:
                seq, _, _ = self.p.command(s, c_last - 1, _plan(motion, r_last - 1))
                injected["late_step"] = (len(s.states), seq)
            if st.applied_point >= PLAN_POINTS + 3 and max(map(abs, st.theta_dot_rad_s)) < _REST_SPEED_RAD_S \
                    and k > 12:
                self.p.idle(0.05)
                break
        return {"from": start, "to": len(s.states), "c_last": c_last, "last_seq": last_seq, "injected": injected}

    def check_missed_commands(self, stop: dict) -> None:
        name = "missed_commands"
        expected = (f"after the last plan (cmd_step {stop['c_last']}): echo (cmd_step, j) with j +1 and "
                    f"missed_commands +1 per plan step")
        states = [st for _, _, st in self.main.states[stop["from"]:stop["to"]]]
        states = states[next((k for k, st in enumerate(states) if st.applied_step == stop["c_last"]), len(states)):]
        problems = []
        if len(states) < PLAN_POINTS:
            problems.append(f"{len(states)} STATEs following cmd_step {stop['c_last']}")
        for a, b in zip(states, states[1:]):
            if b.applied_step != stop["c_last"] or b.applied_point - a.applied_point != b.tick - a.tick:
                problems.append(f"echo ({a.applied_step}, {a.applied_point}) at tick {a.tick} then "
                                f"({b.applied_step}, {b.applied_point}) at tick {b.tick}")
                break
        counted = _counts_per_step(states, "missed_commands")
        if counted:
            problems.append(counted)
        self.add(_fail(name, expected, "; ".join(problems)) if problems else _pass(name, expected))

    def check_braking(self, stop: dict) -> None:
        name = "braking"
        expected = (f"the echo past n_points ({PLAN_POINTS}) and every motor's measured speed below "
                    f"{_REST_SPEED_RAD_S} rad/s within 0.5 s after the plan's end")
        states = [st for _, _, st in self.main.states[stop["from"]:stop["to"]]]
        past = [st for st in states if st.applied_point >= PLAN_POINTS]
        if not past:
            self.add(_fail(name, expected, f"echo up to {max((st.applied_point for st in states), default=None)}"))
            return
        resting = [st for st in past if st.applied_point <= PLAN_POINTS + 50
                   and max(map(abs, st.theta_dot_rad_s)) < _REST_SPEED_RAD_S]
        if not resting:
            self.add(_fail(name, expected, f"speeds {_fmt(past[-1].theta_dot_rad_s)} rad/s at point "
                                           f"{past[-1].applied_point}"))
        else:
            self.add(_pass(name, expected))

    def check_injected(self, stop: dict, name: str, what: str) -> None:
        expected = f"{what} not applied: the echo goes on along cmd_step {stop['c_last']}, cmd_seq stays " \
                   f"{stop['last_seq']}" + (", missed_commands +1 per plan step" if name == "duplicate_command" else "")
        if name not in stop["injected"]:
            self.add(_fail(name, expected, "not run: too few STATEs after the commands stopped"))
            return
        at, seq = stop["injected"][name]
        window = [st for _, _, st in self.main.states[at:at + 4]]
        problems = []
        for b in window[1:]:
            if (b.cmd_seq, b.applied_step) != (stop["last_seq"], stop["c_last"]):
                problems.append(f"tick {b.tick}: cmd_seq {b.cmd_seq}, echo ({b.applied_step}, {b.applied_point})")
                break
        counted = _counts_per_step(window, "missed_commands") if name == "duplicate_command" else None
        if counted:
            problems.append(counted)
        if len(window) < 3:
            problems.append(f"{len(window)} STATEs after it")
        self.add(_fail(name, expected, "; ".join(problems)) if problems else _pass(name, expected))

    # --- forged tag, HOLD, RESTART notice, BYE ------------------------------------------------------

    def check_wrong_tag(self) -> tuple[Motion, int] | None:
        """A forged COMMAND (far-ahead seq), then a good one that starts the next motion."""
        name = "wrong_tag"
        s = self.main
        here = s.states[-1][2]
        label = _index(here) + _LEAD
        expected = ("a COMMAND with a wrong tag (and seq +1000) ignored; the next authentic COMMAND (seq +1) "
                    "entered (at point 0, or 1 when it came just after the decision)")
        self.p.command(s, label, _rest_plan(here.theta_rad), seq=s.seq + 1000, corrupt=True)
        self.p.idle(0.03)
        forged = [st for _, _, st in s.states if st.cmd_seq == s.seq + 1000]
        motion = swing(here.theta_rad, _toward(self.origin, here.theta_rad), 60, origin_rad=self.origin)
        cur = s.states[-1][2]
        label = _index(cur) + _LEAD
        seq, _, _ = self.p.command(s, label, _plan(motion, 0))
        got = self.p.wait(lambda rx: s.states[-1][2].applied_step == label, self.t)
        if forged:
            self.add(_fail(name, expected, "the forged COMMAND was applied"))
        elif got is None:
            st = s.states[-1][2]
            self.add(_fail(name, expected, f"the authentic COMMAND after it (seq {seq}, cmd_step {label}) was not "
                                           f"entered (cmd_seq {st.cmd_seq}, echo ({st.applied_step}, "
                                           f"{st.applied_point}))"))
        elif s.states[-1][2].applied_step != label or s.states[-1][2].applied_point > 1:
            st = s.states[-1][2]
            self.add(_fail(name, expected, f"echo ({st.applied_step}, {st.applied_point}), expected ({label}, 0 or 1)"))
        else:
            self.add(_pass(name, expected))
        return motion, label

    def check_hold(self, motion: Motion, c0: int) -> None:
        name = "hold"
        s = self.main
        expected = ("after a HOLD sent while moving: cmd_seq/cmd_stamp_ns of the HOLD echoed, the plan echo "
                    f"frozen, speed below {_REST_SPEED_RAD_S} rad/s within 0.5 s; a plan with a lower cmd_step "
                    "not applied; one with a higher cmd_step applied at point 0")
        r = 0
        for _ in range(40):  # go on with the motion until plan 12 (near its top speed)
            got = self.p.next_state(s, self.t)
            if got is None:
                break
            r = _index(got[2]) + _LEAD - c0
            if r > 12:
                break
            if r >= 1:
                self.p.command(s, c0 + r, _plan(motion, r))
        hold_step = c0 + r
        seq, stamp, _ = self.p.command(s, hold_step, None, hold=True)
        at = len(s.states)
        self.p.idle(0.5)
        after = [st for _, _, st in s.states[at:]]
        problems = []
        echoed = [st for st in after if st.cmd_seq == seq]
        if not echoed:
            problems.append(f"cmd_seq of the HOLD ({seq}) never echoed ({[st.cmd_seq for st in after[:4]]})")
        else:
            if any(st.cmd_stamp_ns != stamp for st in echoed):
                problems.append("its cmd_stamp_ns not echoed")
            if len({_index(st) for st in echoed[1:]}) > 1 or len({st.applied_step for st in echoed}) > 1:
                problems.append(f"the echo moved: {[(st.applied_step, st.applied_point) for st in echoed[:5]]}")
            if max(map(abs, echoed[-1].theta_dot_rad_s)) >= _REST_SPEED_RAD_S:
                problems.append(f"speeds {_fmt(echoed[-1].theta_dot_rad_s)} rad/s 0.5 s after the HOLD")
        here = s.states[-1][2].theta_rad if s.states else self.origin
        old, _, _ = self.p.command(s, hold_step - 1, _rest_plan(here))
        self.p.idle(0.05)
        if any(st.cmd_seq == old for _, _, st in s.states[-3:]):
            problems.append(f"a plan with cmd_step {hold_step - 1} < the HOLD's {hold_step} was applied")
        newer, _, _ = self.p.command(s, hold_step + 5, _rest_plan(here))
        got = self.p.wait(lambda rx: s.states[-1][2].applied_step == hold_step + 5, self.t)
        if got is None:
            problems.append(f"a plan with cmd_step {hold_step + 5} was not applied")
        elif (s.states[-1][2].applied_step, s.states[-1][2].applied_point) != (hold_step + 5, 0):
            st = s.states[-1][2]
            problems.append(f"the plan after the HOLD echoed ({st.applied_step}, {st.applied_point}), expected "
                            f"({hold_step + 5}, 0)")
        self.add(_fail(name, expected, "; ".join(problems)) if problems else _pass(name, expected))

    def check_restart_notice(self) -> None:
        name = "restart_notice"
        expected = ("a COMMAND of an unknown session answered by one RESTART (52 bytes, hello-key tag) naming its "
                    "session and seq, with the WELCOME's boot_id, no second one within 50 ms; the session goes on")
        s = self.main
        stranger = _Session(id=_new_session_id(), nonce_a=keys.new_nonce())
        key = os.urandom(32)
        n_restarts, n_states = len(self.p.restarts), len(s.states)
        self.p.command(stranger, 1, None, hold=True, seq=77, key=key)
        got = self.p.wait(lambda rx: isinstance(rx.message.payload, Restart), self.t)
        if got is not None:
            first = got.arrival_ns
            for seq in (78, 79, 80):
                self.p.command(stranger, 1, None, hold=True, seq=seq, key=key)
            self.p.poll(first + int((_RESTART_NOTICE_GAP_S - 0.01) * 1e9))
        notices = self.p.restarts[n_restarts:]
        problems = []
        if not notices:
            problems.append("no RESTART")
        else:
            _, header, notice = notices[0]
            if (header.session, notice.seen_seq, notice.boot_id) != (stranger.id, 77, self.boot_id):
                problems.append(f"session {header.session:08x} (sent {stranger.id:08x}), seen_seq {notice.seen_seq} "
                                f"(sent 77), boot_id {notice.boot_id.hex()} (WELCOME's {self.boot_id.hex()})")
            if len(notices) > 1:
                problems.append(f"{len(notices)} RESTARTs within 50 ms")
        if len(s.states) <= n_states:
            problems.append("the session's STATEs stopped")
        self.add(_fail(name, expected, "; ".join(problems)) if problems else _pass(name, expected))

    def check_bye(self) -> None:
        name = "bye"
        s = self.main
        here = s.states[-1][2].theta_rad
        motion = swing(here, _toward(self.origin, here), 60, origin_rad=self.origin)
        run = self.stream(s, motion, 4)
        c_last = max(run["sent"]) if run["sent"] else None
        entered = self.p.wait(lambda rx: bool(s.states) and s.states[-1][2].applied_step == c_last, self.t)
        expected = ("after a BYE sent while following a plan: no STATE of that session (after 50 ms); a new session "
                    "finds the robot at rest where following the plan and braking take it")
        if c_last is None or entered is None:
            self.add(_fail(name, expected, "not run: the plan before the BYE was not entered"))
            return
        st = s.states[-1][2]
        r_last = run["sent"][c_last][1]
        th_end, v_end = motion[min(r_last + PLAN_POINTS - 1, len(motion) - 1)]
        predicted = _rest_of(th_end, v_end)
        at_bye = st.theta_rad
        self.p.bye(s)
        bye_ns = time.monotonic_ns()
        self.p.idle(0.5)
        late = [t for t, _, _ in s.states if t > bye_ns + _BYE_GRACE_S * 1e9]
        fresh = self.main = self.p.session()
        self.p.hello(fresh, resume=True)
        self.p.wait(lambda rx: fresh.key is not None, self.t)
        problems = []
        if late:
            problems.append(f"{len(late)} STATEs of the ended session after the BYE")
        if fresh.key is None:
            problems.append("no WELCOME to a new session after the BYE")
        else:
            self.p.command(fresh, 0, None, hold=True)
            first = self.p.next_state(fresh, self.t)
            if first is None:
                problems.append("no STATE of the new session")
            else:
                theta = first[2].theta_rad
                for m in range(_N):
                    tol = 0.3 * abs(predicted[m] - at_bye[m]) + 2e-3
                    if abs(theta[m] - predicted[m]) > tol:
                        problems.append(f"motor {MOTOR_NAMES[m]} at {theta[m]:.4f} rad, expected {predicted[m]:.4f} "
                                        f"± {tol:.4f} (it was at {at_bye[m]:.4f} at the BYE)")
                        break
                if max(map(abs, first[2].theta_dot_rad_s)) >= _REST_SPEED_RAD_S:
                    problems.append(f"speeds {_fmt(first[2].theta_dot_rad_s)} rad/s")
        self.add(_fail(name, expected, "; ".join(problems)) if problems else _pass(name, expected))

    def check_counters(self) -> None:
        name = "counters"
        expected = ("rejected, clamped, missed_commands, interp_clamps, missed_ticks never decreasing within a "
                    "session; interp_clamps not growing while the first streamed plan was followed")
        problems = []
        fields = ("rejected", "clamped", "missed_commands", "interp_clamps", "missed_ticks")
        for s in self.p.sessions.values():
            for (_, _, a), (_, _, b) in zip(s.states, s.states[1:]):
                for f in fields:
                    if getattr(b, f) < getattr(a, f):
                        problems.append(f"{f} {getattr(a, f)} -> {getattr(b, f)} at tick {b.tick}")
        clean = [st for _, _, st in self.earlier_main.states[self.clean_from:self.clean_to]]
        if len(clean) >= 2 and clean[-1].interp_clamps > clean[0].interp_clamps:
            problems.append(f"interp_clamps {clean[0].interp_clamps} -> {clean[-1].interp_clamps} while following "
                            f"a consistent plan")
        self.add(_fail(name, expected, "; ".join(problems[:3])) if problems else _pass(name, expected))

    def check_restart(self) -> None:
        name = "restart"
        expected = ("after the driver restarted: a RESTART naming the old session (whose COMMANDs go on), a resume "
                    "HELLO (RESUME) answered by a WELCOME with a new boot_id, the new session's first STATE of "
                    "tick 0 with applied_step -1")
        old = self.main
        if self.restart_prompt is not None:
            self.restart_prompt(f"restart the driver now (within {self.cfg.restart_wait_s:g} s)")
        deadline = time.monotonic_ns() + int(self.cfg.restart_wait_s * 1e9)
        resumed: _Session | None = None
        step = _index(old.states[-1][2]) + 1 if old.states else 0
        next_hello = 0
        while time.monotonic_ns() < deadline and resumed is None:
            now = time.monotonic_ns()
            if old.key is not None:
                self.p.command(old, step, None, hold=True)  # the adapter keeps sending in the old session
            if now >= next_hello:
                trial = self.p.session()
                self.p.hello(trial, resume=True)
                next_hello = now + 20_000_000
            self.p.poll(now + 10_000_000)
            for s in self.p.sessions.values():
                if s is not old and s.key is not None and s.welcomes and s.welcomes[0][2].boot_id != self.boot_id:
                    resumed = s
                    break
        if resumed is None:
            self.add(_fail(name, expected, f"no WELCOME with a new boot_id within {self.cfg.restart_wait_s:g} s"))
            return
        new_boot = resumed.welcomes[0][2].boot_id
        notices = [n for _, h, n in self.p.restarts if h.session == old.id and n.boot_id == new_boot]
        self.p.command(resumed, 0, None, hold=True)
        first = self.p.next_state(resumed, self.t)
        if not notices:
            self.add(_fail(name, expected, f"no RESTART naming the old session {old.id:08x} with the new boot_id "
                                           f"(the old session's COMMANDs went on every 10 ms)"))
        elif first is None:
            self.add(_fail(name, expected, "no STATE of the resumed session"))
        elif (first[2].tick, first[2].applied_step) != (0, -1):
            self.add(_fail(name, expected, f"tick {first[2].tick}, applied_step {first[2].applied_step}"))
        else:
            self.add(_pass(name, expected, f"boot_id {self.boot_id.hex()} -> {new_boot.hex()}"))

    # --- the whole run ------------------------------------------------------------------------------

    def run(self) -> list[CheckResult]:
        if not self.handshake():
            self.not_run([n for n in CHECK_NAMES if n not in {r.name for r in self.results}
                          and (n != "restart" or self.cfg.restart_check)], "no session")
            return self.results
        s = self.main
        idle_from = len(s.states) - 1
        self.p.idle(0.2)
        self.check_refuse_step()
        self.p.idle(0.2)
        self.check_state_timing(s.states[idle_from:])
        self.check_hello_replay()
        here = s.states[-1][2].theta_rad
        motion = swing(here, _toward(self.origin, here), 120, origin_rad=self.origin)
        # stop after plan 34: its last point (index 50) is near the motion's top speed, so braking shows
        run = self.stream(s, motion, 34)
        run["to"] = len(s.states)
        self.earlier_main, self.clean_from, self.clean_to = s, run["from"] + 4, run["to"]
        self.check_plan_entry(run)
        self.check_following(run)
        stop = self.stopped(run)
        self.check_missed_commands(stop)
        self.check_braking(stop)
        self.check_injected(stop, "duplicate_command", "exact copies of the newest COMMAND")
        self.check_injected(stop, "late_seq", "an authentic COMMAND with an old seq")
        self.check_injected(stop, "late_step", "an authentic COMMAND with a cmd_step below the newest")
        motion_label = self.check_wrong_tag()
        if motion_label is not None:
            self.check_hold(*motion_label)
        self.check_restart_notice()
        self.check_bye()
        self.check_counters()
        if self.cfg.restart_check:
            self.check_restart()
        return self.results


def check_driver(config: CheckerConfig, *, restart_prompt: Callable[[str], None] | None = None,
                 report: Callable[[CheckResult], None] | None = None) -> list[CheckResult]:
    """Run every check against the driver at ``config.host:config.port``; see the module docstring.

    Args:
        config: where the driver is, the key, the timeouts, whether to run the restart check.
        restart_prompt: called with a message when the user must restart the driver (the
            ``restart`` check); a test passes a function that restarts it.
        report: called with each result as soon as it is known (the CLI prints it).

    Returns:
        The results in :data:`CHECK_NAMES` order (``restart`` only with ``config.restart_check``).

    Raises:
        ConformanceError: the checker's socket cannot be opened or the host resolved.
        HilConfigError: no key and the driver is not on loopback.
    """
    probe = _Probe(config)
    try:
        return _Run(config, probe, restart_prompt, report).run()
    finally:
        probe.close()

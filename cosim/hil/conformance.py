"""A conformance checker for HIL robot drivers (protocol version 3), usable on real hardware.

:func:`check_driver` acts as the adapter side (its own small UDP loop on :mod:`cosim.hil.protocol`)
and drives a running driver through the obligations of ``docs/hil-protocol.md``, section "The
driver's obligations", one check per obligation (Gymnasium's ``check_env`` is the model). Each
check gives a :class:`CheckResult`: passed or not, what was expected and what was seen.
``python -m cosim hil-check`` is the command line around it. The checks live in
:mod:`~cosim.hil.conformance_handshake`, :mod:`~cosim.hil.conformance_plan` and
:mod:`~cosim.hil.conformance_session`; the adapter side they drive in
:mod:`~cosim.hil.conformance_probe`, the test motion in :mod:`~cosim.hil.conformance_motion`.

The robot moves during the check. Every plan it is sent stays within :data:`MAX_EXCURSION_RAD`
of the position the robot reports at the start, below :data:`MAX_SPEED_RAD_S`, with
constant-acceleration segments of at most :data:`PLAN_ACCEL_RAD_S2` and braking at
:data:`BRAKE_DECEL_RAD_S2`; the plans are built and checked against those bounds before any is
sent (:func:`cosim.hil.conformance_motion.swing`).

The run, in order (later checks need a session, so a failed handshake marks them not run):
handshake (``welcome``, ``tick_range``, ``hello_resend``, ``no_state_before_command``,
``first_state``), ``refuse_step``, ``state_timing``, ``hello_replay``, a streamed plan
(``plan_entry``, ``following``), commands stopped (``missed_commands``, ``braking``, with
``duplicate_command``, ``late_seq`` and ``late_step`` injected meanwhile), ``wrong_tag``,
``hold``, ``restart_notice``, ``bye``, ``counters`` and, when asked, ``restart`` (the user
restarts the driver when prompted).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

from cosim.hil.conformance_handshake import HandshakeChecks
from cosim.hil.conformance_motion import (BRAKE_DECEL_RAD_S2, MAX_EXCURSION_RAD, MAX_SPEED_RAD_S, ConformanceError,
                                          swing, toward)
from cosim.hil.conformance_plan import PlanChecks
from cosim.hil.conformance_probe import Probe, ProbeSession
from cosim.hil.conformance_result import SETTLE_S, TICK_NS_RANGE, CheckResult, failed
from cosim.hil.conformance_session import SessionChecks
from cosim.hil.errors import HilConfigError
from cosim.hil.spec import DEFAULT_PORT

__all__ = ["BRAKE_DECEL_RAD_S2", "CHECK_NAMES", "TICK_NS_RANGE", "CheckResult", "CheckerConfig",
           "ConformanceError", "MAX_EXCURSION_RAD", "MAX_SPEED_RAD_S", "check_driver", "swing"]

#: Every check, in the order the run reports them.
CHECK_NAMES = ("welcome", "tick_range", "hello_resend", "no_state_before_command", "first_state", "refuse_step",
               "state_timing", "hello_replay", "plan_entry", "following", "missed_commands", "braking",
               "duplicate_command", "late_seq", "late_step", "wrong_tag", "hold", "restart_notice", "bye",
               "counters", "restart")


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


class _Run(HandshakeChecks, PlanChecks, SessionChecks):
    """One run of the checks against one driver; each ``check_*`` method is one obligation."""

    def __init__(self, config: CheckerConfig, probe: Probe, restart_prompt: Callable[[str], None] | None,
                 report: Callable[[CheckResult], None] | None) -> None:
        self.cfg, self.p = config, probe
        self.restart_prompt = restart_prompt
        self.report = report
        self.results: list[CheckResult] = []
        self.t = config.timeout_s
        self.main: ProbeSession | None = None      # the session the checks run in
        self.earlier: ProbeSession | None = None   # a handshake offered first and never opened
        self.boot_id = b""
        self.tick_ns = 0
        self.origin: tuple[float, ...] = ()
        self.earlier_hello = self.main_hello = b""  # the HELLO datagrams sent, replayed later
        self.last_command = b""                # the newest COMMAND datagram of the stream, repeated later
        # the STATEs (main.states[clean_from:clean_to] of stream_session) in which interp_clamps must not grow
        self.stream_session: ProbeSession | None = None
        self.clean_from = self.clean_to = 0

    def add(self, result: CheckResult) -> CheckResult:
        self.results.append(result)
        if self.report is not None:
            self.report(result)
        return result

    def not_run(self, names: Sequence[str], why: str) -> None:
        for name in names:
            self.add(failed(name, "the check to run", f"not run: {why}"))

    # --- the whole run ------------------------------------------------------------------------------

    def run(self) -> list[CheckResult]:
        if not self.handshake():
            self.not_run([n for n in CHECK_NAMES if n not in {r.name for r in self.results}
                          and (n != "restart" or self.cfg.restart_check)], "no session")
            return self.results
        s = self.main
        self.p.idle(SETTLE_S)  # a simulator restarts its plant as the session opens: timing is judged after it
        idle_from = len(s.states)
        self.p.idle(0.2)
        self.check_refuse_step()
        self.p.idle(0.2)
        self.check_state_timing(s.states[idle_from:])
        self.check_hello_replay()
        here = s.states[-1][2].theta_rad
        motion = swing(here, toward(self.origin, here), 120, origin_rad=self.origin)
        # stop after plan 34: its last point (index 50) is near the motion's top speed, so braking shows
        run = self.stream(s, motion, 34)
        run["to"] = len(s.states)
        self.stream_session, self.clean_from, self.clean_to = s, run["from"] + 4, run["to"]
        self.check_plan_entry(run)
        self.check_following(run)
        stop = self.stopped(run)
        self.check_missed_commands(stop)
        self.check_braking(stop)
        self.check_injected(stop, "duplicate_command", "exact copies of the newest COMMAND")
        self.check_injected(stop, "late_seq", "an authentic COMMAND with an old seq")
        self.check_injected(stop, "late_step", "an authentic COMMAND with a cmd_step below the newest")
        self.check_hold(*self.check_wrong_tag())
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
    probe = Probe(config.host, config.port, config.psk)
    try:
        return _Run(config, probe, restart_prompt, report).run()
    finally:
        probe.close()

"""The HIL link's records: its settings (:class:`LinkConfig`), its status and what one exchange
gives the adapter (:class:`LinkSample`). :mod:`cosim.hil.link` re-exports them with :class:`HilLink`."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from cosim.hil.errors import HilConfigError
from cosim.hil.protocol import State

__all__ = ["PROTOCOL_AUTO", "PROTOCOL_CHOICES", "LinkConfig", "LinkConfigError", "LinkSample", "LinkStatus"]


class LinkConfigError(HilConfigError):
    """A link setting is invalid; the message names it, its value and what was expected."""


class LinkStatus(enum.IntEnum):
    """The adapter's ``link_status`` output."""

    FRESH = 0         # this step brought a new state
    STALE = 1         # no new state this step: the last good one is held
    TRIPPED = 2       # no new state for watchdog_timeout_s (v3: reconnecting for reconnect_timeout_s): latched
    CLOSED = 3        # no session (before open, after close, or the handshake failed)
    RECONNECTING = 4  # v3: resuming the session (the last good state is held, state_valid false)


#: The ``protocol`` setting: 0 negotiates (a v3 and a v2 HELLO at every round), 2 or 3 speaks that version only.
PROTOCOL_AUTO = 0
PROTOCOL_CHOICES = (PROTOCOL_AUTO, 2, 3)


@dataclass(frozen=True, kw_only=True)
class LinkConfig:
    """Where the robot is, how long to wait for it, and the key.

    Attributes:
        host: the robot driver's IPv4 address or host name.
        port: its UDP port (1..65535).
        reply_timeout_s: per step, the longest wait for a new state when none has arrived yet.
        watchdog_timeout_s: no new state for this long trips the link (> reply_timeout_s).
        connect_timeout_s: the longest wait for the answer to HELLO.
        step_s: the communication step (the plan clock's period), sent in HELLO.
        psk: the pre-shared key (:func:`cosim.hil.keys.load_key`); None: no key, allowed only
            when the robot is on loopback (checked at :meth:`HilLink.open`).
        protocol: 0 auto (a v3 and a v2 HELLO at every round; the first WELCOME decides), 2 or 3.
        resume_after_s: v3: no new state for this long starts a resume (a new session; the old
            one's commands go on meanwhile). At or above watchdog_timeout_s the watchdog trips first.
        reconnect_timeout_s: v3: reconnecting for this long without success trips the link.
    """

    host: str = "127.0.0.1"
    port: int
    reply_timeout_s: float = 0.005
    watchdog_timeout_s: float = 0.2
    connect_timeout_s: float = 2.0
    step_s: float = 0.01
    psk: bytes | None = None
    protocol: int = PROTOCOL_AUTO
    resume_after_s: float = 0.08
    reconnect_timeout_s: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host.strip():
            raise LinkConfigError(f"host: expected an IPv4 address or host name, got {self.host!r}")
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 1 <= self.port <= 65535:
            raise LinkConfigError(f"port: expected an integer 1..65535, got {self.port!r}")
        if isinstance(self.protocol, bool) or self.protocol not in PROTOCOL_CHOICES:
            raise LinkConfigError(f"protocol: expected 0 (auto), 2 or 3, got {self.protocol!r}")
        for name in ("reply_timeout_s", "watchdog_timeout_s", "connect_timeout_s", "step_s", "resume_after_s",
                     "reconnect_timeout_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise LinkConfigError(f"{name}: expected a positive number of seconds, got {value!r}")
        if self.watchdog_timeout_s <= self.reply_timeout_s:
            raise LinkConfigError(f"watchdog_timeout_s: expected more than reply_timeout_s = "
                                  f"{self.reply_timeout_s!r} s, got {self.watchdog_timeout_s!r}")
        if self.psk is not None and not (isinstance(self.psk, bytes) and len(self.psk) >= 16):
            raise LinkConfigError(f"psk: expected at least 16 bytes or None, got {type(self.psk).__name__}")

    def __repr__(self) -> str:  # never print the key
        return (f"LinkConfig(host={self.host!r}, port={self.port}, key={'yes' if self.psk else 'none'}, "
                f"protocol={self.protocol}, reply_timeout_s={self.reply_timeout_s}, "
                f"watchdog_timeout_s={self.watchdog_timeout_s}, resume_after_s={self.resume_after_s}, "
                f"reconnect_timeout_s={self.reconnect_timeout_s})")


@dataclass(frozen=True, kw_only=True)
class LinkSample:
    """What one exchange gives the adapter.

    Attributes:
        state: the newest good state (held, echo included, when ``status`` is not FRESH); with
            v3 its theta is corrected to the plan point's time (theta - theta_dot * sample_lag).
        status: FRESH, STALE, RECONNECTING or TRIPPED.
        truth_valid: the state's q and tip are true values (TRUTH_VALID flag).
        rtt_ms: round trip of the newest good state: now minus the send time of the command it
            echoes, on this side's clock (includes the robot's wait for its tick); NaN before the
            robot has applied a command.
        stale_samples: stale steps so far.
        since_fresh_s: time since the newest good state arrived.
    """

    state: State
    status: LinkStatus
    truth_valid: bool
    rtt_ms: float
    stale_samples: int
    since_fresh_s: float

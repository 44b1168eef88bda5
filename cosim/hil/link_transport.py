"""The HIL adapter's datagram layer (:class:`LinkTransport`): its UDP socket to the robot driver, the
sessions and handshakes it holds keys for, sending, and the checks on every received datagram.

:class:`cosim.hil.link.HilLink` builds the protocol on it (handshake, steps, resume). Per received
datagram, in this order (``docs/hil-protocol.md``): size, magic, version (a version-1 peer is
logged once; after negotiation only the negotiated version), kind (one this side never receives:
``wrong_direction``), size of that kind, a key for its session, the tag, finite numbers, then
(without a key only) the robot's address, and the sequence number (per session). Anything else is
dropped and counted by :class:`~cosim.hil.protocol.DropReason`; the ones that could not be
authenticated as new count as ``auth_dropped``. What passes goes to the link's hooks
(:meth:`LinkTransport._on_welcome`, ``_on_restart``, ``_on_state``). Nothing a peer sends can raise here.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import os
import select
import socket
from typing import Callable

from cosim.hil import keys
from cosim.hil.errors import HilConfigError, LinkError
from cosim.hil.link_records import LinkConfig, LinkConfigError
from cosim.hil.protocol import (AUTH_REASONS, HELLO_KEYED, MAX_SIZE, VERSION_3, DropReason, Flag, Header, Kind,
                                ProtocolError, Restart, State, Welcome, decode, encode)

log = logging.getLogger(__name__)

_RECV_BYTES = MAX_SIZE + 1024  # larger than any valid datagram, so an oversize one is read whole and refused
#: Abandoned handshakes and former sessions remembered, so their late datagrams count as stray, not as attacks.
_FORMER_KEPT = 16
_ACCEPTED = (Kind.STATE, Kind.WELCOME, Kind.RESTART)

__all__ = ["LinkSession", "LinkTransport", "new_session_id"]


def new_session_id() -> int:
    """A random nonzero 32-bit session id."""
    while True:
        value = int.from_bytes(os.urandom(4), "little")
        if value:
            return value


@dataclasses.dataclass(eq=False)
class LinkSession:
    """One session of the link, or a handshake for one: its version, id, nonce and (after its
    WELCOME) key; the seq it sent last, the newest seq used from the driver; v3: the driver's
    boot id."""

    version: int
    session: int
    nonce: bytes
    hello_key: bytes
    resume: bool = False
    key: bytes | None = None
    seq: int = 0
    newest_seq: int = 0
    boot_id: bytes | None = None


class LinkTransport:
    """The socket, the sessions and the receive checks of one link; see the module docstring.

    Args:
        versions: the protocol versions spoken until one is negotiated.
        clock_ns: monotonic clock in ns (stamps and timeouts; waits use the real one).
        report: ``report(level, message)`` for one-off notices (no key on loopback, a version-1 peer).
    """

    def __init__(self, versions: tuple[int, ...], clock_ns: Callable[[], int],
                 report: Callable[[int, str], None]) -> None:
        self._clock = clock_ns
        self._report = report
        self._versions = versions
        self._sock: socket.socket | None = None
        self._peer: tuple[str, int] | None = None
        self._psk = keys.NO_KEY
        self._restart_key = b""
        self._current: LinkSession | None = None         # the session whose STATEs are used
        self._pending: list[LinkSession] = []            # handshakes waiting for their WELCOME
        self._known: collections.OrderedDict[int, LinkSession] = collections.OrderedDict()  # by session id
        self._v1_logged: set[tuple] = set()
        #: STATE datagrams dropped as duplicate or late, or superseded by a newer one in a step.
        self.late_samples = 0
        #: Datagrams dropped, by DropReason value, plus ``superseded`` (good states a newer one
        #: replaced within one step), ``refused`` (WELCOMEs refused), ``restart_notices``, ``sent``,
        #: ``received``, ``accepted``, ``send_errors``, ``recv_errors``.
        self.counters: collections.Counter[str] = collections.Counter()

    def _connect(self, config: LinkConfig) -> None:
        """Resolve the robot's address, settle the key (none: loopback only) and open the socket.

        Raises :class:`LinkConfigError` when there is no key and the robot is not on loopback,
        :class:`LinkError` when the host cannot be resolved or the socket cannot be opened.
        """
        try:
            infos = socket.getaddrinfo(config.host, config.port, socket.AF_INET, socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise LinkError(f"host {config.host!r}: cannot resolve it to an IPv4 address: {exc}") from exc
        self._peer = infos[0][4][:2]
        loopback = keys.is_loopback(self._peer[0])
        try:
            self._psk = keys.require_key_or_loopback(config.psk, local="127.0.0.1" if loopback else "0.0.0.0",
                                                     remote=self._peer[0], who="key_file")
        except HilConfigError as exc:
            raise LinkConfigError(f"{exc} (robot at {config.host}:{config.port})") from None
        if config.psk is None:
            self._report(logging.WARNING, f"HIL link to {self._peer[0]}:{self._peer[1]} has no key file: "
                                          f"unauthenticated, allowed because both ends are loopback")
        self._restart_key = keys.hello_key(self._psk, VERSION_3)
        try:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("127.0.0.1" if loopback else "", 0))
            sock.setblocking(False)
        except OSError as exc:
            raise LinkError(f"cannot open a UDP socket for {config.host}:{config.port}: {exc}") from exc
        self._sock = sock

    @property
    def local_address(self) -> tuple[str, int] | None:
        return self._sock.getsockname()[:2] if self._sock is not None else None

    @property
    def current_session(self) -> int | None:
        """The id of the session whose states are used (None before the first WELCOME)."""
        return self._current.session if self._current is not None else None

    def drop_summary(self) -> str:
        """``"reason=count, ..."`` over the drop reasons seen (empty when none)."""
        reasons = {r.value for r in DropReason}
        return ", ".join(f"{k}={v}" for k, v in sorted(self.counters.items()) if k in reasons and v)

    @property
    def dropped(self) -> int:
        """Datagrams dropped for any :class:`DropReason`."""
        return sum(self.counters[r.value] for r in DropReason)

    @property
    def auth_dropped(self) -> int:
        """Datagrams dropped because they could not be authenticated as new (forged, replayed, other
        key, a kind sent the wrong way)."""
        return sum(self.counters[r.value] for r in AUTH_REASONS)

    # --- sessions and sending ------------------------------------------------------------------

    def _handshake(self, version: int, *, session: int | None = None, resume: bool = False) -> LinkSession:
        """A new handshake (session id, fresh nonce) of ``version``, pending until its WELCOME."""
        handshake = LinkSession(version=version, session=new_session_id() if session is None else session,
                                nonce=keys.new_nonce(), hello_key=keys.hello_key(self._psk, version), resume=resume)
        while handshake.session in self._known:  # a random id already ours: draw again
            handshake.session = new_session_id()
        self._known[handshake.session] = handshake
        for sid, known in list(self._known.items()):  # forget the oldest that are neither current nor pending
            if len(self._known) <= _FORMER_KEPT:
                break
            if known is not handshake and known is not self._current and known not in self._pending:
                del self._known[sid]
        self._pending.append(handshake)
        return handshake

    def _send(self, session: LinkSession, kind: Kind, payload, flags: Flag = Flag.NONE) -> None:
        assert self._sock is not None and self._peer is not None
        session.seq += 1
        key = session.hello_key if kind in HELLO_KEYED else session.key
        assert key is not None
        data = encode(Header(kind=kind, session=session.session, seq=session.seq, stamp_ns=self._clock(), flags=flags,
                             version=session.version), payload, key)
        try:
            self._sock.sendto(data, self._peer)
            self.counters["sent"] += 1
        except OSError as exc:  # e.g. no route; the watchdog decides whether the link is lost
            self.counters["send_errors"] += 1
            log.debug("HIL send failed: %s", exc)

    # --- receiving -----------------------------------------------------------------------------

    def _collect(self, deadline_ns: int) -> bool:
        """Read datagrams until one brings a new state or the deadline passes; then drain what is
        queued. Keeps the newest new state. True if there was one."""
        found = False
        while True:
            wait_s = 0.0 if found else max(0.0, (deadline_ns - self._clock()) / 1e9)
            try:
                ready, _, _ = select.select([self._sock], [], [], wait_s)
            except InterruptedError:  # a signal; the loop re-checks the deadline
                continue
            if not ready:
                return found
            try:
                data, address = self._sock.recvfrom(_RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError as exc:  # ICMP errors surface here on some systems; not fatal
                self.counters["recv_errors"] += 1
                log.debug("HIL receive failed: %s", exc)
                continue
            self.counters["received"] += 1
            if self._accept(data, tuple(address[:2])):
                if found:  # a newer state replaced one taken in this same call
                    self.counters["superseded"] += 1
                    self.late_samples += 1
                found = True

    def _key_for(self, header: Header) -> bytes | None:
        if header.kind == Kind.RESTART:  # names a session the driver does not know: checked after the tag
            return self._restart_key
        session = self._known.get(header.session)
        if session is None or session.version != header.version:
            return None
        return session.hello_key if header.kind in HELLO_KEYED else session.key

    def _accept(self, data: bytes, address: tuple) -> bool:
        """Check one datagram (the module docstring) and hand it to its hook; True for a new
        state taken (``_on_state``)."""
        try:
            message = decode(data, self._key_for, accept=_ACCEPTED, versions=self._versions)
        except ProtocolError as exc:
            reason = exc.reason
            if reason == DropReason.UNKNOWN_SESSION and exc.header is not None:
                known = self._known.get(exc.header.session)
                if known is not None and known.key is None and known.version == exc.header.version:
                    reason = DropReason.BEFORE_WELCOME  # our session, its key not known yet: not an attack
            self.counters[reason.value] += 1
            if exc.reason == DropReason.VERSION_1 and address not in self._v1_logged:
                self._v1_logged.add(address)
                self._report(logging.ERROR, f"peer at {address[0]}:{address[1]} speaks HIL protocol v1; this side "
                                            f"speaks v{max(self._versions)} (authenticated plan streaming): update "
                                            f"the robot driver")
            return False
        header = message.header
        keyed = self._psk != keys.NO_KEY
        if not keyed and address != self._peer:  # without a key the address is all there is
            self.counters[DropReason.FOREIGN_ADDRESS.value] += 1
            return False
        if header.kind == Kind.RESTART:
            self._on_restart(header, message.payload)  # type: ignore[arg-type]
            return False
        session = self._known[header.session]
        if header.seq <= session.newest_seq:
            if address != self._peer:
                reason = DropReason.REPLAYED  # authentic bytes sent again by someone else
            else:
                reason = DropReason.DUPLICATE if header.seq == session.newest_seq else DropReason.LATE
                if header.kind == Kind.STATE:
                    self.late_samples += 1
            self.counters[reason.value] += 1
            return False
        if header.kind == Kind.WELCOME:
            self._on_welcome(session, header, message.payload)  # type: ignore[arg-type]
            return False
        session.newest_seq = header.seq
        if session is not self._current:  # an abandoned handshake's or a former session's state
            self.counters[DropReason.STRAY.value] += 1
            return False
        self.counters["accepted"] += 1
        return self._on_state(header, message.payload)  # type: ignore[arg-type]

    # --- the link's hooks ----------------------------------------------------------------------

    def _on_welcome(self, session: LinkSession, header: Header, welcome: Welcome) -> None:
        """An authentic, new WELCOME to a HELLO of ``session`` (its nonce not checked yet)."""
        raise NotImplementedError

    def _on_restart(self, header: Header, restart: Restart) -> None:
        """An authentic RESTART notice (v3), naming any session."""
        raise NotImplementedError

    def _on_state(self, header: Header, state: State) -> bool:
        """A new, authentic STATE of the current session; True when it is taken."""
        raise NotImplementedError

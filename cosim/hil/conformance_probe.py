"""The conformance checker's adapter side (:mod:`cosim.hil.conformance`): one UDP socket, the
sessions it offers (HELLO, COMMAND, BYE of protocol version 3, on :mod:`cosim.hil.protocol`) and
everything the driver sends back, decoded and kept per session with its arrival time. Its own
small loop: it does not use the adapter's link (:mod:`cosim.hil.link`), so a defect there cannot
hide one of the driver's."""

from __future__ import annotations

import collections
import logging
import os
import select
import socket
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

from cosim.hil import keys
from cosim.hil.conformance_motion import BRAKE_DECEL_RAD_S2, PLAN_STEP_S, ConformanceError
from cosim.hil.protocol import (MAX_SIZE, VERSION_3, Bye, Command, DropReason, Flag, Header, Hello, Kind, Message,
                                Point, ProtocolError, Restart, State, Welcome, decode, encode)
from plant_models import plant_spec
from plant_models.params import MOTOR_NAMES

log = logging.getLogger("cosim.hil.conformance")

__all__ = ["Probe", "ProbeSession", "Received", "new_session_id"]

_RECV_BYTES = MAX_SIZE + 1024
_N = len(MOTOR_NAMES)


def new_session_id() -> int:
    while True:
        value = int.from_bytes(os.urandom(4), "little")
        if value:
            return value


@dataclass
class ProbeSession:
    """One session the checker offers: its keys, its own seq, what the driver sent in it."""

    id: int
    nonce_a: bytes
    seq: int = 0
    key: bytes | None = None
    welcomes: list[tuple[int, Header, Welcome]] = field(default_factory=list)
    states: list[tuple[int, Header, State]] = field(default_factory=list)
    sent: dict[int, int] = field(default_factory=dict)  # COMMAND seq -> stamp_ns


@dataclass(frozen=True)
class Received:
    arrival_ns: int
    message: Message


class Probe:
    """The checker's adapter side: one UDP socket, the sessions it offered, everything received."""

    def __init__(self, host: str, port: int, psk: bytes | None) -> None:
        """Resolve ``host:port`` and open the socket; ``psk`` None: no key (loopback only).

        Raises ConformanceError (unresolvable host, no socket), HilConfigError (no key, not loopback).
        """
        try:
            infos = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise ConformanceError(f"host {host!r}: cannot resolve it to an IPv4 address: {exc}") from exc
        self.peer = infos[0][4][:2]
        loopback = keys.is_loopback(self.peer[0])
        self.psk = keys.require_key_or_loopback(psk, local="127.0.0.1" if loopback else "0.0.0.0",
                                                remote=self.peer[0], who="hil-check --key-file")
        self.hello_key = keys.hello_key(self.psk, version=VERSION_3)
        self.sessions: dict[int, ProbeSession] = {}
        self.restarts: list[tuple[int, Header, Restart]] = []
        self.dropped: collections.Counter[str] = collections.Counter()
        self.other: list[Received] = []
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind(("127.0.0.1" if loopback else "", 0))
        except OSError as exc:
            self._sock.close()
            raise ConformanceError(f"cannot open a UDP socket for {host}:{port}: {exc}") from exc
        self._sock.setblocking(False)

    def close(self) -> None:
        self._sock.close()

    # --- sending --------------------------------------------------------------------------------

    def session(self) -> ProbeSession:
        s = ProbeSession(id=new_session_id(), nonce_a=keys.new_nonce())
        self.sessions[s.id] = s
        return s

    def send(self, data: bytes) -> None:
        try:
            self._sock.sendto(data, self.peer)
        except OSError as exc:  # the driver's port may be closed (a restart); the checks see the silence
            log.debug("hil-check send failed: %s", exc)

    def _header(self, s: ProbeSession, kind: Kind, flags: Flag, seq: int | None) -> Header:
        if seq is None:
            s.seq += 1
            seq = s.seq
        return Header(kind=kind, session=s.id, seq=seq, stamp_ns=time.monotonic_ns(), flags=flags, version=VERSION_3)

    def hello(self, s: ProbeSession, *, step_s: float = PLAN_STEP_S, resume: bool = False) -> bytes:
        values = plant_spec.start_values()
        hello = Hello(step_s=step_s, noise_seed=int(values["noise_seed"]), tau_noise_scale=values["tau_noise_scale"],
                      friction_scale=values["friction_scale"], backlash_scale=values["backlash_scale"],
                      stiffness_scale=values["stiffness_scale"],
                      theta0_rad=tuple(float(values[f"theta0_{m}"]) for m in MOTOR_NAMES), nonce=s.nonce_a)
        data = encode(self._header(s, Kind.HELLO, Flag.RESUME if resume else Flag.NONE, None), hello, self.hello_key)
        self.send(data)
        return data

    def command(self, s: ProbeSession, cmd_step: int, points: Sequence[Point] | None, *, hold: bool = False,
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

    def bye(self, s: ProbeSession) -> None:
        assert s.key is not None
        self.send(encode(self._header(s, Kind.BYE, Flag.NONE, None), Bye(), s.key))

    # --- receiving ------------------------------------------------------------------------------

    def _key_for(self, header: Header) -> bytes | None:
        if header.kind in (Kind.WELCOME, Kind.RESTART):
            return self.hello_key
        s = self.sessions.get(header.session)
        return s.key if s is not None else None

    def poll(self, until_ns: int, *, first: bool = False) -> list[Received]:
        """Receive until ``until_ns`` (at least once, without waiting, when it has passed); with
        ``first``, return as soon as a batch of valid datagrams has been read."""
        got: list[Received] = []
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

    def _accept(self, data: bytes) -> Received | None:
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
            self.other.append(Received(now, message))
        return Received(now, message)

    def wait(self, predicate: Callable[[Received], bool], timeout_s: float) -> Received | None:
        """The first datagram received within ``timeout_s`` for which ``predicate`` is true."""
        deadline = time.monotonic_ns() + int(timeout_s * 1e9)
        while True:
            for rx in self.poll(deadline, first=True):
                if predicate(rx):
                    return rx
            if time.monotonic_ns() >= deadline:
                return None

    def first_state(self, s: ProbeSession, predicate: Callable[[State], bool], timeout_s: float) -> State | None:
        """The first STATE of ``s`` received within ``timeout_s`` for which ``predicate`` is true.

        Judged datagram by datagram: on a loaded machine one poll may bring two STATEs, and the
        newest of them is a tick later than the one that answers the question."""
        rx = self.wait(lambda rx: (isinstance(rx.message.payload, State) and rx.message.header.session == s.id
                                   and predicate(rx.message.payload)), timeout_s)
        return rx.message.payload if rx is not None else None

    def next_state(self, s: ProbeSession, timeout_s: float) -> tuple[int, Header, State] | None:
        n = len(s.states)
        rx = self.wait(lambda _rx: len(s.states) > n, timeout_s)
        return s.states[n] if rx is not None else None

    def idle(self, seconds: float) -> None:
        self.poll(time.monotonic_ns() + int(seconds * 1e9))

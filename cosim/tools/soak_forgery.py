"""The HIL soak's attacker and CPU load: what the ``forgery`` and ``cpu`` scenarios put beside a run.

:class:`Attacker` listens on the emulator's ``--tap-port`` (the emulator copies every datagram it
receives there) and, about 50 ms after each captured datagram, sends to the emulator's port from
its own socket: the datagram unchanged (a replay), a copy with one payload byte flipped, a copy
with its sequence number bumped and the old tag, and a copy claiming protocol version 1. It
counts what it sent; the soak compares that with the datagrams the robot and the adapter
dropped (``auth_dropped``) and with the commands the robot applied from a foreign address
(``foreign_applied``, which must stay 0).

Only the wire layout's fixed header is assumed (protocol v2, ``docs/hil-protocol.md``): ``<4sBBHIIQ``
= magic, version (byte 4), kind, flags, session, sequence number (bytes 12-15, little-endian),
timestamp; then the payload; then a 16-byte tag. Nothing of :mod:`cosim.hil` is imported.
"""

from __future__ import annotations

import collections
import logging
import socket
import struct
import subprocess
import sys
import threading
import time
from typing import Any, Callable

log = logging.getLogger(__name__)

HEADER_BYTES = 24
TAG_BYTES = 16
VERSION_OFFSET = 4
SEQ_OFFSET = 12
REPLAY_AFTER_S = 0.05
SEQ_BUMP = 1000
_SEEN_KEPT = 50_000  # digests of datagrams already handled (the tap also copies our own forgeries back)


def variants(datagram: bytes) -> list[tuple[str, bytes]]:
    """What the attacker sends for one captured datagram: [(kind, bytes)], kinds
    ``replay``, ``flipped_byte``, ``bumped_seq``, ``v1``."""
    d = bytes(datagram)
    out = [("replay", d)]
    if len(d) >= HEADER_BYTES + TAG_BYTES:
        payload = len(d) - HEADER_BYTES - TAG_BYTES
        i = HEADER_BYTES + payload // 2 if payload > 0 else HEADER_BYTES - 1  # payload, else the timestamp
        flipped = bytearray(d)
        flipped[i] ^= 0xFF
        out.append(("flipped_byte", bytes(flipped)))
        bumped = bytearray(d)
        seq = struct.unpack_from("<I", d, SEQ_OFFSET)[0]
        struct.pack_into("<I", bumped, SEQ_OFFSET, (seq + SEQ_BUMP) & 0xFFFFFFFF)
        out.append(("bumped_seq", bytes(bumped)))
    if len(d) > VERSION_OFFSET:
        v1 = bytearray(d)
        v1[VERSION_OFFSET] = 1
        out.append(("v1", bytes(v1)))
    return out


class Attacker:
    """A sniffer on the tap port that replays and forges what it sees (see the module docstring).

    Args:
        host: where to bind (loopback).
        delay_s: how long after capture a datagram is replayed.
        clock: time.monotonic (tests).
    """

    def __init__(self, *, host: str = "127.0.0.1", delay_s: float = REPLAY_AFTER_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, 0))
        self.sock.settimeout(0.005)
        self.tap_port: int = self.sock.getsockname()[1]
        self.delay_s, self._clock = delay_s, clock
        self.captured = 0
        self.sent: collections.Counter[str] = collections.Counter()
        self.send_errors = 0
        self._seen: set[int] = set()
        self._seen_order: collections.deque[int] = collections.deque()
        self._pending: collections.deque[tuple[float, bytes]] = collections.deque()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._target: tuple[str, int] | None = None

    def _remember(self, data: bytes) -> bool:
        """True if ``data`` is new (then remembered)."""
        h = hash(data)
        if h in self._seen:
            return False
        self._seen.add(h)
        self._seen_order.append(h)
        if len(self._seen_order) > _SEEN_KEPT:
            self._seen.discard(self._seen_order.popleft())
        return True

    def poll(self) -> None:
        """One round: take what the tap delivered, send what is due (the thread calls this in a loop)."""
        try:
            data, _ = self.sock.recvfrom(65536)
        except socket.timeout:
            data = None
        except OSError as exc:  # e.g. ICMP port unreachable reported on a later call
            log.debug("attacker: recv: %s", exc)
            data = None
        if data is not None and self._remember(data):
            self.captured += 1
            self._pending.append((self._clock() + self.delay_s, data))
        now = self._clock()
        while self._pending and self._pending[0][0] <= now and self._target is not None:
            _, d = self._pending.popleft()
            for kind, fake in variants(d):
                self._remember(fake)
                try:
                    self.sock.sendto(fake, self._target)
                except OSError as exc:
                    self.send_errors += 1
                    log.debug("attacker: send: %s", exc)
                    continue
                self.sent[kind] += 1

    def start(self, target: tuple[str, int]) -> None:
        self._target = target
        self._thread = threading.Thread(target=self._run, name="soak-attacker", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.poll()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self.sock.close()

    def report(self) -> dict[str, Any]:
        """``{"captured", "sent": {kind: n}, "forged_sent": all but the v1 ones, "v1_sent", "send_errors"}``."""
        v1 = self.sent.get("v1", 0)
        return {"captured": self.captured, "sent": dict(self.sent), "forged_sent": sum(self.sent.values()) - v1,
                "v1_sent": v1, "send_errors": self.send_errors}


class BusyLoad:
    """``n`` child processes that spin on a core each until :meth:`stop` (the ``cpu`` scenario)."""

    def __init__(self, n: int = 2) -> None:
        self.procs: list[subprocess.Popen] = []
        self.n = n

    def start(self) -> None:
        for _ in range(self.n):
            self.procs.append(subprocess.Popen([sys.executable, "-c", "while True: pass"],
                                               stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL))

    def stop(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
        for p in self.procs:
            p.wait(timeout=10)
        self.procs.clear()

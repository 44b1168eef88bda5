"""The emulator's fault injection on one direction of the link: loss, bursts, delay, jitter,
reordering, duplication, drawn per datagram from a seeded generator (:class:`FaultyChannel`)."""

from __future__ import annotations

import collections
import random

from cosim.hil.emulator_config import FaultConfig

__all__ = ["FaultyChannel"]

_REORDER_HOLD_STEPS = 1.5
_DUPLICATE_GAP_S = 0.001


class FaultyChannel:
    """Decides when (and whether, and how often) each datagram of one direction is delivered.

    Draws per datagram, in this order, from its own seeded generator: burst (a burst in progress
    loses the datagram; the datagram right after a burst passes, so bursts never merge; else one
    draw starts a new burst with the probability that gives the long-run ``burst_loss`` fraction,
    and one more its length), loss, jitter, reorder, duplicate.
    """

    def __init__(self, faults: FaultConfig, step_s: float, rng: random.Random) -> None:
        self.faults, self.rng = faults, rng
        self._reorder_ns = int(_REORDER_HOLD_STEPS * step_s * 1e9)
        self._burst_left = 0
        self._after_burst = False
        # After a burst of mean length L, one datagram passes, then each starts a burst with
        # probability p: 1/p good ones per burst, a lost share L / (L + 1/p); solved for p.
        f, mean = faults.burst_loss, faults.mean_burst_len
        self._burst_start = f / (mean * (1.0 - f)) if f > 0 else 0.0
        self.counts: collections.Counter[str] = collections.Counter()

    def schedule(self, now_ns: int) -> list[int]:
        """Delivery times (ns) of one datagram offered at ``now_ns``: [] lost, two duplicated."""
        f, rng = self.faults, self.rng
        if self._burst_left > 0:
            self._burst_left -= 1
            self.counts["lost"] += 1
            self.counts["burst_lost"] += 1
            self._after_burst = self._burst_left == 0
            return []
        if self._after_burst:  # one datagram between bursts, so no two merge into a longer one
            self._after_burst = False
        elif self._burst_start and rng.random() < self._burst_start:
            self._burst_left = rng.randint(*f.burst_len) - 1
            self.counts["lost"] += 1
            self.counts["burst_lost"] += 1
            self.counts["bursts"] += 1
            return []
        if f.loss and rng.random() < f.loss:
            self.counts["lost"] += 1
            return []
        delay_s = f.delay_s
        if f.jitter_s:
            delay_s = max(0.0, delay_s + rng.uniform(-f.jitter_s, f.jitter_s))
        t = now_ns + int(delay_s * 1e9)
        if f.reorder and rng.random() < f.reorder:
            t += self._reorder_ns
            self.counts["reordered"] += 1
        times = [t]
        if f.duplicate and rng.random() < f.duplicate:
            times.append(t + int(_DUPLICATE_GAP_S * 1e9))
            self.counts["duplicated"] += 1
        return times

"""The HIL soak's scenarios: what each one adds to the emulator's and the master's command lines.

:data:`SCENARIOS`: single faults (``clean`` … ``forgery``), faults that come together
(``delay_stall``, ``loss_delay_stall``, ``jitter_stall``, ``reorder_dup``), a simulated
driver-process restart (``restart``) and the robot tick rates real drivers use (``tick_1ms`` …
``tick_8ms``). Every one but ``severe`` and ``forgery`` is judged as a fault the link must
tolerate (:func:`cosim.tools.soak_verdicts.checks_for`). A table only: :mod:`cosim.tools.hil_soak`
runs them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

from cosim.core.errors import ConfigError


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """One soak scenario: what is added to the emulator's and the master's command lines.

    ``quick_emulator_args``: the emulator's options in a ``--quick`` soak instead of
    ``emulator_args`` (None: the same), for a fault that would otherwise fall outside the 10 s window.
    """

    name: str
    description: str
    emulator_args: tuple[str, ...] = ()
    master_args: tuple[str, ...] = ()
    busy_processes: int = 0
    forgery: bool = False
    quick_emulator_args: tuple[str, ...] | None = None

    def emulator_argv(self, quick: bool) -> tuple[str, ...]:
        """The emulator's options of this scenario in a quick or a full soak."""
        return self.quick_emulator_args if quick and self.quick_emulator_args is not None else self.emulator_args

    @property
    def tick_ms(self) -> float | None:
        """The driver tick this scenario asks the emulator for (``--tick-ms``), ms; None: its default."""
        args = self.emulator_args
        return float(args[args.index("--tick-ms") + 1]) if "--tick-ms" in args else None

    def restarts_before(self, stop_s: float, *, quick: bool) -> int:
        """How many simulated driver restarts (``--restart-at S``) fall before ``stop_s``."""
        args = self.emulator_argv(quick)
        return sum(1 for flag, value in zip(args, args[1:]) if flag == "--restart-at" and float(value) < stop_s)


#: The master's stall of the combined scenarios: 50 ms every 5 s (``--inject-stall DURATION_S,PERIOD_S``).
_STALLS = ("--inject-stall", "0.05,5")
#: Driver restarts and ticks other than 10 ms exist only in protocol 3: the emulator refuses them
#: with ``--protocol 2``, which an ``--emulator-cmd`` may give (the last one counts).
_V3 = ("--protocol", "3")


def _tick(ms: int) -> Scenario:
    return Scenario(name=f"tick_{ms}ms", description=f"the driver ticks every {ms} ms",
                    emulator_args=(*_V3, "--tick-ms", str(ms)))


SCENARIOS: Mapping[str, Scenario] = {s.name: s for s in (
    Scenario(name="clean", description="no faults"),
    Scenario(name="loss10", description="10 % datagram loss each way", emulator_args=("--loss", "0.1")),
    Scenario(name="burst", description="10 % loss in bursts of 3-5",
             emulator_args=("--burst-loss", "0.1", "--burst-len", "3,5")),
    Scenario(name="delay", description="20 ms one-way delay, 5 ms jitter",
             emulator_args=("--delay-ms", "20", "--jitter-ms", "5")),
    Scenario(name="stall", description="the master sleeps 150 ms every 3 s",
             master_args=("--inject-stall", "0.15,3")),
    Scenario(name="cpu", description="two busy processes beside the run", busy_processes=2),
    # The design said motor W; measured on test 2, W's command moves 1.9 mrad (max 0.05 rad/s)
    # between 5 and 12 s, so a W stall there is invisible to any supervisor. R moves 26 rad at up
    # to 3.8 rad/s: its stall is the severe fault the scenario means (tripped in 0.20 s).
    Scenario(name="severe", description="motor R stalls at 5 s: a supervised stop",
             emulator_args=("--stall-motor", "R", "--stall-at", "5")),
    Scenario(name="forgery", description="a sniffer replays and forges what it sees", forgery=True),
    # Faults that come together: a delay is harmless alone and so is a late master step; together
    # they have made the loop oscillate, so pairs are judged as well as single faults.
    Scenario(name="delay_stall", description="15 ms one-way delay, the master sleeps 50 ms every 5 s",
             emulator_args=("--delay-ms", "15"), master_args=_STALLS),
    Scenario(name="loss_delay_stall", description="10 % loss and 15 ms delay each way, 50 ms stalls every 5 s",
             emulator_args=("--loss", "0.1", "--delay-ms", "15"), master_args=_STALLS),
    Scenario(name="jitter_stall", description="10 ± 8 ms one-way delay, 50 ms stalls every 5 s",
             emulator_args=("--delay-ms", "10", "--jitter-ms", "8"), master_args=_STALLS),
    Scenario(name="reorder_dup", description="10 % reordered, 10 % duplicated, 10 ms one-way delay",
             emulator_args=("--reorder", "0.1", "--duplicate", "0.1", "--delay-ms", "10")),
    # A restart at 15 s lies outside --quick's 10 s window: the quick soak restarts at 5 s.
    Scenario(name="restart", description="the driver process restarts (at 15 s; --quick: 5 s), 150 ms without a driver",
             emulator_args=(*_V3, "--restart-at", "15", "--restart-gap-ms", "150"),
             quick_emulator_args=(*_V3, "--restart-at", "5", "--restart-gap-ms", "150")),
    _tick(1), _tick(2), _tick(4), _tick(8),
)}


def parse_scenarios(text: str | None) -> tuple[str, ...]:
    """``"a,b"`` -> ("a", "b"), in the given order; None -> every scenario.

    Raises:
        ConfigError: an unknown or repeated name (the message lists the known ones).
    """
    if text is None:
        return tuple(SCENARIOS)
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in SCENARIOS]
    if unknown or not names:
        raise ConfigError(f"--scenarios: expected comma-separated names from {', '.join(SCENARIOS)}, "
                          f"got {text!r}" + (f" (unknown: {', '.join(unknown)})" if unknown else ""))
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ConfigError(f"--scenarios: expected every scenario once, got {', '.join(repeated)} repeated")
    return names

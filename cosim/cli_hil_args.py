"""The arguments of the HIL subcommands (``emulate``, ``hil-key``, ``hil-check``, ``hil-soak``):
one ``add_*`` per subcommand, called by :mod:`cosim.cli`'s parser; their handlers are
:mod:`cosim.cli_hil_commands`'."""

from __future__ import annotations

import argparse
from pathlib import Path

from cosim.core.paths import DEFAULT_FMU_DIR


def add_emulate(sub: argparse._SubParsersAction) -> None:
    """``emulate``'s arguments."""
    em = sub.add_parser("emulate", help="serve the plant FMU as a robot over the HIL protocol (UDP, real time)")
    em.add_argument("--host", default="127.0.0.1", help="address to bind (127.0.0.1)")
    em.add_argument("--port", type=int, default=None, help="UDP port; 0 = any free one, printed at start "
                                                            "(default: the adapter's default port)")
    em.add_argument("--fmu", type=Path, default=DEFAULT_FMU_DIR / "MicroIgesPlant.fmu", help="the plant FMU")
    em.add_argument("--key-file", type=Path, default=None, dest="key_file",
                    help="pre-shared key file, mode 0600 (see hil-key); without one: loopback only")
    em.add_argument("--loss", type=float, default=0.0, help="probability a datagram is lost, each direction (0)")
    em.add_argument("--burst-loss", type=float, default=0.0, dest="burst_loss",
                    help="long-run fraction of datagrams lost in bursts, each direction (0)")
    em.add_argument("--burst-len", default="3,5", dest="burst_len", metavar="MIN,MAX",
                    help="datagrams per loss burst, uniform in MIN..MAX (3,5)")
    em.add_argument("--delay-ms", type=float, default=0.0, dest="delay_ms", help="one-way delay, ms (0)")
    em.add_argument("--jitter-ms", type=float, default=0.0, dest="jitter_ms",
                    help="each delay uniform in [D-J, D+J] ms, clipped at 0 (0)")
    em.add_argument("--reorder", type=float, default=0.0, help="probability a datagram is held back 15 ms (0)")
    em.add_argument("--duplicate", type=float, default=0.0, help="probability a datagram is sent twice (0)")
    em.add_argument("--seed", type=int, default=0, help="seed of the fault draws (0)")
    em.add_argument("--stall-motor", default=None, dest="stall_motor", metavar="M",
                    help="motor (R, e1, e2, W, j1) whose servo target freezes where it is at --stall-at")
    em.add_argument("--stall-at", type=float, default=None, dest="stall_at_s", metavar="S",
                    help="session time of the stall, s")
    em.add_argument("--tap-port", type=int, default=None, dest="tap_port", metavar="P",
                    help="copy every datagram the robot receives to 127.0.0.1:P (a sniffer)")
    em.add_argument("--summary-json", type=Path, default=None, dest="summary_json", metavar="F",
                    help="write the counters as JSON to F every second and at exit")
    em.add_argument("--hold-after-ms", type=float, default=100.0, dest="hold_after_ms",
                    help="no command for this long: states carry HOLDING (100)")
    em.add_argument("--protocol", type=int, choices=(2, 3), default=3,
                    help="HIL protocol version served (3); 2: the version-2 robot exactly")
    em.add_argument("--tick-ms", type=float, default=10.0, dest="tick_ms", metavar="T",
                    help="protocol 3: the driver's tick, 1..10 ms; the plant is stepped with it (10)")
    em.add_argument("--brake-decel", type=float, default=100.0, dest="brake_decel", metavar="A",
                    help="protocol 3: the driver's own braking deceleration with no plan, rad/s2 (100)")
    em.add_argument("--restart-at", type=float, action="append", default=[], dest="restart_at", metavar="S",
                    help="protocol 3: simulate a driver restart at S s of session time (repeatable)")
    em.add_argument("--restart-gap-ms", type=float, default=100.0, dest="restart_gap_ms", metavar="G",
                    help="how long the restarted driver's socket stays closed, ms (100)")
    em.add_argument("--no-rt-priority", action="store_false", dest="rt_priority",
                    help="keep the normal scheduling priority (default: try SCHED_FIFO, SCHED_RR, nice, as a robot "
                         "driver runs; the emulated robot's ticks then hold beside a busy machine)")

def add_hil_key(sub: argparse._SubParsersAction) -> None:
    """``hil-key``'s arguments."""
    hk = sub.add_parser("hil-key", help="write a fresh HIL pre-shared key file (mode 0600)")
    hk.add_argument("file", type=Path, help="the new key file (must not exist, nor lie in a git work tree)")
    hk.add_argument("--force", action="store_true",
                    help="write it inside a git work tree all the same (a deliberate, git-ignored place); "
                         "an existing file is still never overwritten")

def add_hil_check(sub: argparse._SubParsersAction) -> None:
    """``hil-check``'s arguments."""
    from cosim.hil.conformance import MAX_EXCURSION_RAD, MAX_SPEED_RAD_S
    from cosim.hil.spec import DEFAULT_PORT

    hc = sub.add_parser(
        "hil-check", help="test a running robot driver against the HIL protocol v3 obligations",
        description=f"Acts as the adapter and drives a running robot driver through every obligation of "
                    f"docs/hil-protocol.md; prints PASS/FAIL per check, exit 0 only if all pass. THE ROBOT MOVES: "
                    f"every plan stays within +-{MAX_EXCURSION_RAD} rad of where the robot stands at the start and "
                    f"below {MAX_SPEED_RAD_S} rad/s; keep it clear and its own limits armed.")
    hc.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"the driver's UDP port ({DEFAULT_PORT})")
    hc.add_argument("--host", default="127.0.0.1", help="the driver's address (127.0.0.1)")
    hc.add_argument("--key-file", type=Path, default=None, dest="key_file",
                    help="pre-shared key file, mode 0600 (see hil-key); without one: loopback only")
    hc.add_argument("--timeout", type=float, default=2.0, dest="timeout_s",
                    help="the longest wait for any one answer of the driver, s (2)")
    hc.add_argument("--json", type=Path, default=None, dest="json", metavar="F", help="write the results as JSON to F")
    hc.add_argument("--restart-check", action="store_true", dest="restart_check",
                    help="also check a driver restart: restart the driver process when prompted (within 60 s)")

def add_hil_soak(sub: argparse._SubParsersAction) -> None:
    """``hil-soak``'s arguments."""
    hs = sub.add_parser("hil-soak", help="test 2 through the robot emulator under fault scenarios, with verdicts")
    hs.add_argument("--out", type=Path, default=Path("results/hil_soak"), help="output folder (results/hil_soak)")
    hs.add_argument("--quick", action="store_true", help="only the first 10 s of every run (--stop-time 10; restart then restarts the driver at 5 s)")
    hs.add_argument("--scenarios", default=None, metavar="A,B,...",
                    help="comma-separated scenarios (default: all: clean,loss10,burst,delay,stall,cpu,severe,forgery,"
                         "delay_stall,loss_delay_stall,jitter_stall,reorder_dup,restart,tick_1ms,tick_2ms,tick_4ms,"
                         "tick_8ms)")
    hs.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR, help="where FMUs are looked up")
    hs.add_argument("--timeout", type=float, default=None, dest="timeout_s",
                    help="kill a run after this many seconds (default 180 quick, 600 full)")
    hs.add_argument("--set", action="append", default=[], dest="overrides", metavar="COMP.PARAM=VALUE",
                    help="an FMU parameter for every run, the plant reference's too (e.g. controller.*); repeatable")
    hs.add_argument("--emulator-cmd", default=None, dest="emulator_cmd", metavar="CMD",
                    help="the robot emulator's command line, options appended (default: python -m cosim emulate)")

"""Session-wide test set-up.

pythonfmu's native wrapper can abort a process at exit ("corrupted double-linked list", exit 134)
after several pythonfmu FMUs were loaded into it: a use-after-free in its unload handlers, not in
our code. A test session that loaded FMUs must not be at its mercy, so once pytest has printed its
summary we flush and leave with os._exit(exit status), skipping the library's unload handlers.
tests/cosim/test_exit_isolation.py checks that CLI runs, which do the same, exit cleanly.
"""

from __future__ import annotations

import os
import sys


def pytest_unconfigure(config) -> None:  # runs after the terminal summary is written
    status = getattr(config, "_tendon_exitstatus", None)
    if status is None:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(int(status))


def pytest_sessionfinish(session, exitstatus) -> None:
    session.config._tendon_exitstatus = exitstatus

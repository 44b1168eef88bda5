"""``python -m cosim``: the command line (see :mod:`cosim.cli`).

The process ends through :func:`cosim.cli.entry_point`, which flushes and calls ``os._exit``:
pythonfmu's native unload handlers can abort a process at exit after several FMUs were loaded,
and they must not turn a finished run into exit 134.
"""

from cosim.cli import entry_point

if __name__ == "__main__":
    entry_point()

"""``rti-nmpc``: the front door. Every package contributes its subcommands to one parser::

    rti-nmpc sim | compare | plot | scenarios | profile     (sim.cli)
    rti-nmpc fly | plant                                   (bridge.cli)
    rti-nmpc identify                                      (identify.cli)
    rti-nmpc sweep                                         (sweep.cli)

Each package's ``add_subcommands(subparsers)`` adds its parsers, each with
``set_defaults(func=handler)`` and ``handler(args) -> int`` (the exit code). The imports are
plain and static (the import graph is ``rti_nmpc <- sim <- bridge <- identify``,
``sim <- sweep``, and this module on top); a package's heavy or optional dependencies
(numba kernels' compilation, matplotlib, Dask, pymavlink) are imported by its handlers, so
``rti-nmpc --help`` stays quick and a missing one is reported when its subcommand runs.

One error policy for every subcommand: bad input (:class:`~rti_nmpc.errors.UsageError`, any
other :class:`~rti_nmpc.errors.RtiNmpcError`, a ``ValueError``), a file that cannot be read or
written (``OSError``) or a missing optional dependency prints one line
``rti-nmpc: error: ...`` on stderr and exits 2; never a traceback. Ctrl-C exits 130.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

import bridge.cli
import identify.cli
import identify.review
import sim.cli
import sweep.cli
from rti_nmpc import __version__
from rti_nmpc.errors import RtiNmpcError
from sim.cliargs import PROG

__all__ = ["KERNEL_LOGGER", "OPTIONAL_DEPENDENCIES", "build_parser", "main"]

#: the core's logger for its one-time notices (rti_nmpc.kernels: the first compilation)
KERNEL_LOGGER = "rti_nmpc.kernels"

#: optional dependency (top-level module) -> the extra that installs it
OPTIONAL_DEPENDENCIES: dict[str, str] = {
    "pymavlink": "mavlink",
    "matplotlib": "plot",
    "pyulog": "ulog",
    "dask": "sweep",
    "distributed": "sweep",
    "pyarrow": "sweep",
    "qpsolvers": "backends",
}


def build_parser() -> argparse.ArgumentParser:
    """The ``rti-nmpc`` parser with every package's subcommands."""
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Real-time-iteration Lyapunov NMPC for quadrotors: simulation, "
        "comparison with the paper's Appendix F, and tools.",
    )
    parser.add_argument("-V", "--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    # ``plot`` of a flight log (.tlog/.bin/.ulg) is identify's flight review; sim, below
    # identify, receives it as a handler
    sim.cli.add_subcommands(sub, flight_review=identify.review.plot_command)
    bridge.cli.add_subcommands(sub)
    identify.cli.add_subcommands(sub)
    sweep.cli.add_subcommands(sub)
    return parser


def _one_line(msg: object) -> str:
    return " ".join(str(msg).split())


def _error(msg: object) -> int:
    print(f"{PROG}: error: {_one_line(msg)}", file=sys.stderr)
    return 2


def _missing_dependency(exc: ImportError) -> str | None:
    """The one-line message of a missing optional dependency, or None (another import error:
    a bug, not the user's to fix, so it is not hidden)."""
    top = (exc.name or "").partition(".")[0]
    extra = OPTIONAL_DEPENDENCIES.get(top)
    if extra is None:
        return None
    return f"this command needs {top}, which is not installed: pip install 'rti-nmpc[{extra}]'"


def _run(args: argparse.Namespace) -> int:
    """The subcommand's handler under the one error policy (see the module docstring)."""
    try:
        return int(args.func(args))
    except (RtiNmpcError, ValueError) as exc:  # UsageError is an RtiNmpcError
        return _error(exc)
    except OSError as exc:
        return _error(f"{exc.filename or ''}: {exc.strerror or exc}" if exc.filename else exc)
    except ImportError as exc:
        msg = _missing_dependency(exc)
        if msg is None:
            raise
        return _error(msg)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``rti-nmpc``; returns the exit code (0 ok, 2 bad input, others as the
    subcommand documents)."""
    parser = build_parser()
    try:
        args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    except SystemExit as exc:  # argparse already printed usage and the error (or the help)
        return int(exc.code) if isinstance(exc.code, int) else 2
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    notices = None if getattr(args, "quiet", False) else _show_core_notices()
    try:
        return _run(args)
    finally:
        if notices is not None:
            logging.getLogger(KERNEL_LOGGER).removeHandler(notices)


def _show_core_notices() -> logging.Handler:
    """Show the core's INFO notices on stderr as ``rti-nmpc: ...`` lines (the kernels'
    first compilation: "compiling the controller kernels, first run only"); the core itself
    prints nothing. Returns the handler (removed again when the command ends)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(f"{PROG}: %(message)s"))
    handler.setLevel(logging.INFO)
    logger = logging.getLogger(KERNEL_LOGGER)
    logger.addHandler(handler)
    if logger.getEffectiveLevel() > logging.INFO:
        logger.setLevel(logging.INFO)
    return handler

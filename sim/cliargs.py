"""Argument types and names shared by every package's subcommands (sim, bridge, identify,
sweep); the front door (:mod:`cli.main`) assembles them.

A value an ``argparse`` type rejects is reported by argparse as one usage line and exit 2;
a handler that finds bad input raises :class:`rti_nmpc.errors.UsageError` (or another
:class:`~rti_nmpc.errors.RtiNmpcError`), which the front door prints as one line, exit 2.
"""

from __future__ import annotations

import argparse
import math

from rti_nmpc.errors import UsageError

__all__ = ["PROG", "UsageError", "dead_time_arg", "nonneg_float", "positive_float"]

#: the command's name, as printed in usage and error lines.
PROG = "rti-nmpc"


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give a number > 0") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: give a number > 0")
    return v


def nonneg_float(text: str) -> float:
    """argparse type: a finite number >= 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give a number >= 0") from None
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"{text!r}: give a number >= 0")
    return v


def dead_time_arg(text: str) -> float | str:
    """argparse type of ``--dead-time``: auto, off or seconds in [0, 5]."""
    if text in ("auto", "off"):
        return text
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: use auto, off or seconds >= 0") from None
    if not (v >= 0 and v <= 5):
        raise argparse.ArgumentTypeError(f"{text!r}: use auto, off or seconds in [0, 5]")
    return v

"""The ``rti-nmpc`` command: the front door above every package (:mod:`cli.main`).

Each package contributes its subcommands (``sim.cli``, ``bridge.cli``, ``identify.cli``,
``sweep.cli``: ``add_subcommands(subparsers)``); nothing below imports this package.
"""

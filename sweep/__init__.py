"""Robustness sweeps of rti-nmpc on Dask: ``rti-nmpc sweep SWEEP.toml``.

A sweep file (:mod:`sweep.spec`) names base scenarios, the controllers to compare and the
scenario keys to vary (a grid and/or random draws). Every (run, controller) row is the same
closed loop as ``rti-nmpc sim`` (the scenario loader with the row's keys set, the simulator,
the metrics: :mod:`sweep.task`), run on an embedded Dask cluster or an existing one
(:mod:`sweep.engine`), written as it goes (:mod:`sweep.store`), then summarized
(:mod:`sweep.summary`) and drawn (:mod:`sweep.plots`). This package sits above ``sim`` (it
imports ``sim`` and ``rti_nmpc``; only the front door :mod:`cli.main` imports it); Dask is
imported only by :mod:`sweep.engine`.

    from sweep.spec import load_sweep
    sw = load_sweep("robustness")          # the built-in study
    print(sw.n_rows, sw.command(0, 0))     # rows, and the command that runs row (0, 0) alone
"""

"""Vehicle identification: K, tau and dead time per axis from flight logs or an excitation flight.

Built on the bridge's public link/flight API and on sim; neither of them (nor sweep or the core
``rti_nmpc``) imports it. The modules, from the command down:

* :mod:`identify.cli` - the ``rti-nmpc identify`` subcommand (``add_subcommands``; its handler
  ``command``); :mod:`identify.report` its report, JSON, plot and the vehicle built from the fits;
  :mod:`identify.connect` the ``--connect`` path (plan, fly, read back the ``.tlog``).
* :mod:`identify.excite` - the excitation flight (an :class:`bridge.flight.Flight` subclass) and
  its plan (steps per axis inside a box).
* :mod:`identify.fit` - the first-order-plus-delay fit per axis (SPEC section 1) and its
  acceptance checks; :mod:`identify.output_error` the output-error cost it minimizes.
* :mod:`identify.logs` - read any flight log (:func:`~identify.logs.read_any`) and put it on the
  fit's grid (:func:`~identify.logs.load_uniform`), dispatching to the readers:
  :mod:`identify.tlog` (MAVLink ``.tlog``; :mod:`identify.tlogscan` scans it,
  :mod:`identify.vehicleclock` maps its stamps to the vehicle clock), :mod:`identify.simlog`
  (our ``.npz`` / ``.csv``), :mod:`identify.dataflash` (ArduPilot ``.bin``;
  :mod:`identify.dataflashscan` scans it) and :mod:`identify.ulog` (PX4 ``.ulg``).
* :mod:`identify.recording` - what every reader produces (:class:`~identify.recording.Recording`,
  events on the vehicle clock), the helpers they share, and
  :func:`~identify.recording.resample` onto the uniform grid.
* :mod:`identify.review` - the flight review figure (``rti-nmpc plot FLIGHT.tlog|.bin|.ulg``;
  the front door hands its ``plot_command`` to sim's ``plot``).
"""

"""MAVLink bridge of rti-nmpc: fly the controller against ArduPilot/PX4 (or the plant stub).

Modules: :mod:`bridge.frames` (every frame conversion, pure), :mod:`bridge.setpoint`
(SET_POSITION_TARGET_LOCAL_NED type_mask and fields), :mod:`bridge.dialect` (ArduPilot and
PX4 modes and rules; :mod:`bridge.mavdefs` the MAVLink values), :mod:`bridge.mavlink_io` (the
link: heartbeat, filtering, signing, streams, commands, .tlog), :mod:`bridge.flight` (the
flight, in pieces: :mod:`bridge.session` the connected vehicle, :mod:`bridge.procedures` each
autopilot's set-up and take-off, :mod:`bridge.control_loop`, :mod:`bridge.fence_guard`,
:mod:`bridge.ending`, :mod:`bridge.flight_report`), :mod:`bridge.stub` (the SITL-like plant
stub, a test double of an autopilot), :mod:`bridge.cli` (``fly``, and ``plant`` from
:mod:`bridge.plant_cli`),
:mod:`bridge.testing` (the stub and a flight in one process, for tests),
:mod:`bridge._simapi` (the one place that imports ``sim``).

Identification (fits, log readers, the excitation flight) is the package ``identify``,
which builds on this one.

Importing the package does not import pymavlink; the modules that talk MAVLink do.
"""

"""Harness for the tests that fly real autopilots in software-in-the-loop (marker ``sitl``).

API (everything bounded in time; every process started here runs in its own process group in a
``tempfile.TemporaryDirectory`` and is ALWAYS stopped on exit of the ``with`` block, also on a
test failure or Ctrl-C; loopback addresses only)::

    from sitl_support import arducopter_sitl, px4_sitl, find_sitl, fly_cli  # tests/ is on sys.path

    with arducopter_sitl(speedup=10) as ac:          # ArduCopter, a free -I instance
        ac.serial0        # "tcp:127.0.0.1:5770" (the bridge's link; udpin:... with serial0="udp")
        ac.serial1        # "tcp:127.0.0.1:5772" (a second link, e.g. a GCS changing modes)
        ac.serial2        # "tcp:127.0.0.1:5773"
        ac.instance, ac.workdir, ac.output()          # -I N, scratch dir, its stdout+stderr so far
        ac.kill()         # SIGKILL the process group now (fault injection)

    with px4_sitl() as px:                            # PX4 SIH (real time), a free -i instance
        px.offboard       # "udpin:127.0.0.1:14541" for -i 1 (PX4 sends from 14580+N to 14540+N)
        px.gcs            # "udpout:127.0.0.1:18571" (its GCS link; PX4 answers the sender)
        px.system_id      # N + 1 (rcS sets MAV_SYS_ID = instance + 1)
        px.commander("mode", "auto:loiter")           # px4-commander --instance N ... (bounded)

    res = fly_cli(["--connect", ac.serial0, "--scenario", "circle", ...], timeout_s=120,
                  on_line=lambda line: ...)           # ``python -m cli fly`` in a subprocess
    res.returncode, res.output, res.wall_s, res.lines

* ``find_sitl()`` / ``find_px4_sitl()``: the folder (``$RTI_NMPC_SITL_DIR`` /
  ``$RTI_NMPC_PX4_SITL_DIR``, else ``<repo>/../shared/sitl`` / ``<repo>/../shared/px4-sitl``)
  or None; ``sitl_missing_reason()`` / ``px4_missing_reason()`` say why (for ``pytest.skip``).
  The fixtures in ``tests/conftest.py`` (``sitl_dir``, ``px4_dir``, ``px4_tree``) skip with it.
* Instances: ``pick_instance`` takes the first candidate whose ports are all free and whose
  lock file (``<tmp>/rti-nmpc-sitl-<kind>-<N>.lock``, flock, held for the process lifetime) is
  not held by another run. Candidates: ``instances=`` or ``$RTI_NMPC_SITL_INSTANCES`` /
  ``$RTI_NMPC_PX4_INSTANCES`` (comma-separated), else 1..9.
  ArduCopter ``-I N`` uses TCP 5760/5762/5763 + 10 N and UDP 5501 + 10 N; PX4 ``-i N`` uses
  UDP 18570/14580/14280/13030/19450 + N and sends its offboard link to 14540 + N (port shifts
  read from ``px4-sitl/etc/init.d-posix/px4-rc.mavlink``; its GCS link sends to 14550 for every
  instance, so clients reach it with ``udpout`` to 18570 + N instead).
* Selection: SITL tests carry ``@pytest.mark.sitl``; ``pyproject.toml`` deselects them by default
  (``addopts = -m "not sitl"``), so the README's ``python -m pytest -q`` stays fast; run them with
  ``python -m pytest -q -m sitl`` (``.ci/run`` does when the SITL folders are present).
* Lifetime: each process is also started under ``timeout`` (``max_life_s``, default 600 s) and
  with PR_SET_PDEATHSIG, so it cannot outlive a killed test run for long.
  Start it from the thread that stays alive for the whole ``with`` block (the test's).
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import os
import selectors
import signal
import socket
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

REPO = Path(__file__).resolve().parents[1]
LOOPBACK = "127.0.0.1"
SITL_DIR_ENV = "RTI_NMPC_SITL_DIR"
PX4_DIR_ENV = "RTI_NMPC_PX4_SITL_DIR"
PX4_TARBALL = "px4-sitl-sih.tar.gz"
DEFAULT_INSTANCES = tuple(range(1, 10))


# -- locating the SITL folders --------------------------------------------------------------------
def _sitl_candidate(env: str, name: str) -> Path:
    override = os.environ.get(env)
    return Path(override) if override else REPO.parent / "shared" / name


def find_sitl() -> Path | None:
    """The ArduCopter SITL folder (holding ``arducopter`` and ``copter.parm``) or None."""
    d = _sitl_candidate(SITL_DIR_ENV, "sitl")
    ok = (d / "arducopter").is_file() and os.access(d / "arducopter", os.X_OK)
    return d if ok and (d / "copter.parm").is_file() else None


def sitl_missing_reason() -> str:
    d = _sitl_candidate(SITL_DIR_ENV, "sitl")
    return (
        f"ArduCopter SITL not found: {d} has no executable 'arducopter' and 'copter.parm' "
        f"(set ${SITL_DIR_ENV} to the folder holding them)"
    )


def find_px4_sitl() -> Path | None:
    """The PX4 SITL folder (holding ``px4-sitl-sih.tar.gz``) or None."""
    d = _sitl_candidate(PX4_DIR_ENV, "px4-sitl")
    return d if (d / PX4_TARBALL).is_file() else None


def px4_missing_reason() -> str:
    d = _sitl_candidate(PX4_DIR_ENV, "px4-sitl")
    return f"PX4 SITL not found: no {d / PX4_TARBALL} (set ${PX4_DIR_ENV} to its folder)"


# -- instances and ports --------------------------------------------------------------------------
def _port_free(port: int, kind: int) -> bool:
    """True if ``port`` can be bound on every interface (the autopilots bind 0.0.0.0)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # ignore TIME_WAIT leftovers
        try:
            s.bind(("", port))
        except OSError:
            return False
    return True


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that nobody uses right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


def arducopter_ports(instance: int) -> tuple[list[int], list[int]]:
    """(TCP ports, UDP ports) that ArduCopter ``-I instance`` binds."""
    b = 10 * instance
    return [5760 + b, 5762 + b, 5763 + b], [5501 + b]


def px4_ports(instance: int) -> list[int]:
    """UDP ports PX4 ``-i instance`` binds, plus 14540 + N where the bridge listens."""
    return [p + instance for p in (18570, 14580, 14280, 13030, 19450, 14540)]


def _candidates(env: str, instances: Sequence[int] | None) -> list[int]:
    if instances is not None:
        return list(instances)
    text = os.environ.get(env, "").strip()
    if text:
        return [int(v) for v in text.replace(" ", "").split(",") if v]
    return list(DEFAULT_INSTANCES)


def pick_instance(
    kind: str, instances: Sequence[int] | None = None, timeout_s: float = 120.0
) -> tuple[int, IO[str]]:
    """(instance, held lock file) for ``kind`` "arducopter" or "px4"; waits (bounded) while all
    candidates are taken (another test run). Close the file to release the instance."""
    env = "RTI_NMPC_SITL_INSTANCES" if kind == "arducopter" else "RTI_NMPC_PX4_INSTANCES"
    cands = _candidates(env, instances)
    deadline = time.monotonic() + timeout_s
    while True:
        for n in cands:
            lock = open(  # noqa: SIM115 - held until the process stops
                Path(tempfile.gettempdir()) / f"rti-nmpc-sitl-{kind}-{n}.lock", "w"
            )
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                lock.close()
                continue
            if kind == "arducopter":
                tcp, udp = arducopter_ports(n)
                free = all(_port_free(p, socket.SOCK_STREAM) for p in tcp) and all(
                    _port_free(p, socket.SOCK_DGRAM) for p in udp
                )
            else:
                free = all(_port_free(p, socket.SOCK_DGRAM) for p in px4_ports(n))
            if free:
                return n, lock
            lock.close()
        if time.monotonic() >= deadline:
            raise RuntimeError(
                f"no free {kind} SITL instance among {cands} within {timeout_s:g} s (ports in "
                f"use or locked by another run); set {env} to other instance numbers"
            )
        time.sleep(0.5)


# -- processes ------------------------------------------------------------------------------------
try:  # loaded here, not in the child: nothing but the call runs between fork and exec
    _PRCTL: Any = ctypes.CDLL(None, use_errno=True).prctl
except (OSError, AttributeError):  # pragma: no cover - not glibc/Linux
    _PRCTL = None
_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # runs in the child between fork and exec
    if _PRCTL is not None:
        _PRCTL(_PR_SET_PDEATHSIG, int(signal.SIGTERM))


def _spawn(
    argv: list[str], cwd: Path, log_path: Path, max_life_s: float, env: dict[str, str] | None
) -> subprocess.Popen[bytes]:
    with log_path.open("wb") as log:
        return subprocess.Popen(
            ["timeout", "--kill-after=5", f"{max_life_s:g}", *argv],
            cwd=cwd,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=_die_with_parent,
            env=env,
        )


def stop_process_group(proc: subprocess.Popen[bytes], grace_s: float = 3.0) -> None:
    """SIGTERM the process group, SIGKILL after ``grace_s``; always reaps ``proc``."""
    for sig, wait_s in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 5.0)):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, sig)
        try:
            proc.wait(wait_s)
        except subprocess.TimeoutExpired:
            continue
        # the leader is gone; make sure nothing of the group survives it
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)
        return


def _wait_text(
    proc: subprocess.Popen[bytes], log_path: Path, needles: Sequence[str], timeout_s: float
) -> str:
    """Wait until every needle appears in the log (bounded); raise with the log tail if not."""
    deadline = time.monotonic() + timeout_s
    while True:
        text = log_path.read_text(errors="replace") if log_path.exists() else ""
        if all(n in text for n in needles):
            return text
        if proc.poll() is not None or time.monotonic() >= deadline:
            why = f"exited with {proc.returncode}" if proc.poll() is not None else "timed out"
            raise RuntimeError(
                f"SITL {why} within {timeout_s:g} s before printing {list(needles)}; "
                f"last output:\n{text[-2000:]}"
            )
        time.sleep(0.05)


@dataclass
class SitlProcess:
    """A running autopilot process (common part)."""

    instance: int
    workdir: Path
    log_path: Path
    proc: subprocess.Popen[bytes]

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def output(self) -> str:
        """Everything it printed so far (stdout and stderr)."""
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def kill(self) -> None:
        """SIGKILL its process group now (fault injection: the autopilot vanishes)."""
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(5.0)


@dataclass
class ArduCopterSitl(SitlProcess):
    """ArduCopter SITL ``-I instance``; ``serialK`` are pymavlink connection strings."""

    speedup: float = 1.0
    serial0: str = ""
    serial1: str = ""
    serial2: str = ""


@contextlib.contextmanager
def arducopter_sitl(
    speedup: float = 10.0,
    *,
    serial0: str = "tcp",
    instance: int | None = None,
    instances: Sequence[int] | None = None,
    extra_args: Sequence[str] = (),
    start_timeout_s: float = 20.0,
    max_life_s: float = 600.0,
    sitl_dir: Path | None = None,
) -> Iterator[ArduCopterSitl]:
    """Start ArduCopter SITL (``--model + --speedup N --defaults copter.parm -I N -w``).

    ``serial0="tcp"``: SERIAL0 listens on TCP 5760 + 10 N (``ac.serial0 = "tcp:127.0.0.1:..."``);
    ``serial0="udp"``: ``--serial0 udpclient:127.0.0.1:P`` with a free port P, and
    ``ac.serial0 = "udpin:127.0.0.1:P"`` (the client listens). SERIAL1/2 are TCP 5762/5763 + 10 N.
    The block is entered once the serial ports are set up (bounded by ``start_timeout_s``);
    the EKF needs a few more seconds (about 3 s wall at x10, 40 s at x1), which the bridge
    waits for itself.
    """
    d = sitl_dir or find_sitl()
    if d is None:
        raise RuntimeError(sitl_missing_reason())
    if instance is None:
        n, lock = pick_instance("arducopter", instances)
    else:
        n, lock = pick_instance("arducopter", [instance])
    base = 5760 + 10 * n
    if serial0 == "tcp":
        s0_arg, s0_url, s0_needle = "tcp:0", f"tcp:{LOOPBACK}:{base}", f"SERIAL0 on TCP port {base}"
    elif serial0 == "udp":
        port = free_udp_port()
        s0_arg, s0_url = f"udpclient:{LOOPBACK}:{port}", f"udpin:{LOOPBACK}:{port}"
        s0_needle = f"UDP connection {LOOPBACK}:{port}"
    else:
        lock.close()
        raise ValueError(f"serial0={serial0!r}: give 'tcp' or 'udp'")
    try:
        with tempfile.TemporaryDirectory(prefix=f"rti-nmpc-arducopter-I{n}-") as tmp:
            work = Path(tmp)
            log = work / "arducopter.log"
            argv = [
                str(d / "arducopter"),
                "--model",
                "+",
                "--speedup",
                f"{speedup:g}",
                "--defaults",
                str(d / "copter.parm"),
                f"-I{n}",
                "-w",
                "--serial0",
                s0_arg,
                *extra_args,
            ]
            proc = _spawn(argv, work, log, max_life_s, None)
            try:
                _wait_text(
                    proc,
                    log,
                    [
                        s0_needle,
                        f"SERIAL1 on TCP port {base + 2}",
                        f"SERIAL2 on TCP port {base + 3}",
                    ],
                    start_timeout_s,
                )
                yield ArduCopterSitl(
                    n,
                    work,
                    log,
                    proc,
                    speedup=speedup,
                    serial0=s0_url,
                    serial1=f"tcp:{LOOPBACK}:{base + 2}",
                    serial2=f"tcp:{LOOPBACK}:{base + 3}",
                )
            finally:
                stop_process_group(proc)
    finally:
        lock.close()


# -- PX4 ------------------------------------------------------------------------------------------
_PX4_TREE: tempfile.TemporaryDirectory[str] | None = None
_PX4_TREE_LOCK = threading.Lock()


def unpack_px4(dest: Path, px4_dir: Path | None = None) -> Path:
    """Unpack the PX4 tarball into ``dest``; return the ``px4-sitl`` folder inside it."""
    d = px4_dir or find_px4_sitl()
    if d is None:
        raise RuntimeError(px4_missing_reason())
    with tarfile.open(d / PX4_TARBALL) as tf:
        if sys.version_info >= (3, 12):
            tf.extractall(dest, filter="tar")
        else:  # pragma: no cover - older Pythons have no extraction filters
            tf.extractall(dest)
    root = dest / "px4-sitl"
    if not (root / "bin" / "px4").is_file():
        raise RuntimeError(f"{d / PX4_TARBALL} has no px4-sitl/bin/px4")
    return root


def shared_px4_tree() -> Path:
    """The PX4 tree unpacked once per interpreter (a temporary directory removed at exit)."""
    global _PX4_TREE
    with _PX4_TREE_LOCK:
        if _PX4_TREE is None:
            tmp = tempfile.TemporaryDirectory(prefix="rti-nmpc-px4-tree-")
            try:
                unpack_px4(Path(tmp.name))
            except BaseException:
                tmp.cleanup()
                raise
            _PX4_TREE = tmp
        return Path(_PX4_TREE.name) / "px4-sitl"


def cleanup_px4_tree() -> None:
    """Remove the tree of :func:`shared_px4_tree` (the session fixture calls it at the end)."""
    global _PX4_TREE
    with _PX4_TREE_LOCK:
        if _PX4_TREE is not None:
            _PX4_TREE.cleanup()
            _PX4_TREE = None


@dataclass
class Px4Sitl(SitlProcess):
    """PX4 SIH ``-i instance``: links, system id and the ``px4-<module>`` clients."""

    tree: Path = Path()
    offboard: str = ""
    gcs: str = ""
    system_id: int = 1

    def client(self, module: str, *args: str, timeout_s: float = 10.0) -> str:
        """Run ``px4-<module> --instance N args...`` (bounded); return its output."""
        r = subprocess.run(
            [str(self.tree / "bin" / f"px4-{module}"), "--instance", str(self.instance), *args],
            cwd=self.workdir,
            stdin=subprocess.DEVNULL,
            capture_output=True,
            timeout=timeout_s,
            check=False,
        )
        return (r.stdout + r.stderr).decode(errors="replace")

    def commander(self, *args: str, timeout_s: float = 10.0) -> str:
        """``px4-commander --instance N args...``, e.g. ``("mode", "auto:loiter")``."""
        return self.client("commander", *args, timeout_s=timeout_s)


@contextlib.contextmanager
def px4_sitl(
    *,
    instance: int | None = None,
    instances: Sequence[int] | None = None,
    tree: Path | None = None,
    wait_ready: bool = True,
    start_timeout_s: float = 40.0,
    max_life_s: float = 600.0,
) -> Iterator[Px4Sitl]:
    """Start PX4 SIH (airframe 10040 ``sihsim_quadx``, real time) with ``-d -i N -w WORK``.

    Entered once "Startup script returned successfully" (and with ``wait_ready``
    "Ready for takeoff", 4-15 s after start) is in its output, bounded by ``start_timeout_s``.
    ``tree``: an unpacked ``px4-sitl`` folder (default: :func:`shared_px4_tree`).
    """
    root = tree or shared_px4_tree()
    n, lock = pick_instance("px4", [instance] if instance is not None else instances)
    try:
        with tempfile.TemporaryDirectory(prefix=f"rti-nmpc-px4-i{n}-") as tmp:
            work = Path(tmp)
            log = work / "px4.log"
            env = dict(os.environ)
            env.update(
                PX4_SYS_AUTOSTART="10040", PX4_SIMULATOR="sihsim", PX4_SIM_MODEL="sihsim_quadx"
            )
            argv = [str(root / "bin" / "px4"), "-d", "-i", str(n), "-w", str(work)]
            argv.append(str(root / "etc"))
            proc = _spawn(argv, work, log, max_life_s, env)
            try:
                needles = ["Startup script returned successfully"]
                if wait_ready:
                    needles.append("Ready for takeoff")
                _wait_text(proc, log, needles, start_timeout_s)
                yield Px4Sitl(
                    n,
                    work,
                    log,
                    proc,
                    tree=root,
                    offboard=f"udpin:{LOOPBACK}:{14540 + n}",
                    gcs=f"udpout:{LOOPBACK}:{18570 + n}",
                    system_id=n + 1,
                )
            finally:
                stop_process_group(proc)
    finally:
        lock.close()


# -- MAVProxy -------------------------------------------------------------------------------------
def find_mavproxy() -> str | None:
    """Path of ``mavproxy.py`` next to this interpreter (the venv) or on PATH, or None."""
    here = Path(sys.executable).parent / "mavproxy.py"
    if here.is_file():
        return str(here)
    for d in os.environ.get("PATH", "").split(os.pathsep):
        p = Path(d) / "mavproxy.py"
        if d and p.is_file() and os.access(p, os.X_OK):
            return str(p)
    return None


@contextlib.contextmanager
def mavproxy(
    master: str,
    outs: Sequence[str],
    *,
    start_timeout_s: float = 20.0,
    max_life_s: float = 600.0,
    extra_args: Sequence[str] = (),
) -> Iterator[SitlProcess]:
    """Run ``mavproxy.py --master MASTER --out O ... --daemon --non-interactive`` (bounded).

    Entered once it has started its outputs; stopped with its process group at exit.
    """
    exe = find_mavproxy()
    if exe is None:
        raise RuntimeError("mavproxy.py not found (pip install MAVProxy)")
    with tempfile.TemporaryDirectory(prefix="rti-nmpc-mavproxy-") as tmp:
        work = Path(tmp)
        log = work / "mavproxy.log"
        argv = [sys.executable, exe, "--master", master]
        for o in outs:
            argv += ["--out", o]
        argv += ["--daemon", "--non-interactive", "--state-basedir", str(work), *extra_args]
        proc = _spawn(argv, work, log, max_life_s, None)
        try:
            _wait_text(proc, log, [f"Connect {master}"], start_timeout_s)
            yield SitlProcess(0, work, log, proc)
        finally:
            stop_process_group(proc)


# -- reading what the bridge recorded ------------------------------------------------------------
def tlog_messages(path: str | Path, types: Sequence[str] | None = None) -> list[tuple[float, Any]]:
    """(wall time s, message) of every frame in a ``.tlog`` (optionally only ``types``), in
    file order (the order the bridge received/sent them)."""
    from bridge.mavlink_io import mavutil_v2

    mavutil = mavutil_v2()
    out: list[tuple[float, Any]] = []
    mlog = mavutil.mavlink_connection(str(path), notimestamps=False)
    try:
        for _ in range(10_000_000):  # bounded by the file size in practice
            msg = mlog.recv_match(blocking=False, type=list(types) if types else None)
            if msg is None:
                break
            out.append((float(getattr(msg, "_timestamp", 0.0)), msg))
    finally:
        mlog.close()
    return out


def sent_setpoints(path: str | Path, source_component: int = 191) -> list[tuple[float, Any]]:
    """The SET_POSITION_TARGET_LOCAL_NED frames the bridge sent (its component id)."""
    return [
        (t, m)
        for t, m in tlog_messages(path, ["SET_POSITION_TARGET_LOCAL_NED"])
        if m.get_srcComponent() == source_component
    ]


def check_holds_are_not_fallbacks(log: Any, loop: dict[str, Any], metrics: dict[str, Any]) -> None:
    """Assert: stale-telemetry holds count in ``loop["hold_samples"]``, not in
    ``metrics["fallback_steps"]`` (which counts only the controller's own fallbacks, e.g. a
    failed solve). ``log``: the flight's ``SimLog``."""
    import numpy as np

    stale = log.status == "telemetry_stale"
    assert int(stale.sum()) == loop["hold_samples"]
    assert set(log.fallback[stale].tolist()) <= {"none"}
    own = log.fallback[~stale]
    assert metrics["fallback_steps"] == int(np.sum((own != "none") & (own != "")))


# -- running the bridge ---------------------------------------------------------------------------
@dataclass
class FlyRun:
    """A finished ``python -m cli fly`` (``rti-nmpc fly``) subprocess."""

    returncode: int
    lines: list[tuple[float, str]] = field(default_factory=list)  # (wall s since start, line)
    wall_s: float = 0.0

    @property
    def output(self) -> str:
        return "".join(line for _, line in self.lines)

    def first_time(self, needle: str) -> float | None:
        """Wall seconds (since start) of the first line containing ``needle``, or None."""
        return next((t for t, line in self.lines if needle in line), None)


def fly_cli(
    args: Sequence[str],
    *,
    timeout_s: float = 180.0,
    on_line: Callable[[str], None] | None = None,
    command: str = "fly",
    on_start: Callable[[subprocess.Popen[bytes]], None] | None = None,
) -> FlyRun:
    """Run ``python -m cli <command> ARGS`` (``rti-nmpc <command>``, default ``fly``), bounded
    by ``timeout_s``.

    Its stdout+stderr are read line by line (each line time-stamped); ``on_line(line)`` is
    called for each, in this thread (fault injection: kill the SITL on "flying ...");
    ``on_start(proc)`` once the process is started (to signal it later, for example).
    On timeout the process group gets SIGINT (the bridge's Ctrl-C path), then is killed, and
    an AssertionError says so.
    """
    env = dict(os.environ, PYTHONUNBUFFERED="1", MPLBACKEND="Agg")
    t0 = time.monotonic()
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli", command, *args],
        cwd=REPO,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
        preexec_fn=_die_with_parent,
        env=env,
    )
    if on_start is not None:  # e.g. keep the process to send it a signal later
        on_start(proc)
    run = FlyRun(-1)
    assert proc.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    buf = b""
    timed_out = False
    try:
        while True:
            left = t0 + timeout_s - time.monotonic()
            if left <= 0:
                timed_out = True
                break
            if not sel.select(min(left, 0.5)):
                if proc.poll() is not None:
                    break
                continue
            chunk = os.read(proc.stdout.fileno(), 65536)
            if not chunk:
                break
            buf += chunk
            while b"\n" in buf:
                raw, buf = buf.split(b"\n", 1)
                line = raw.decode(errors="replace") + "\n"
                run.lines.append((time.monotonic() - t0, line))
                if on_line is not None:
                    on_line(line)
        if timed_out:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGINT)
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(15.0)
        else:
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(15.0)
    finally:
        sel.close()
        if proc.poll() is None:
            stop_process_group(proc, grace_s=1.0)
        proc.stdout.close()
    if buf:
        run.lines.append((time.monotonic() - t0, buf.decode(errors="replace")))
    run.returncode = int(proc.returncode)
    run.wall_s = time.monotonic() - t0
    if timed_out:
        raise AssertionError(
            f"python -m cli {command} did not finish within {timeout_s:g} s; output:\n"
            + run.output[-4000:]
        )
    return run

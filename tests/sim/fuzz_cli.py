"""Fuzz the file inputs of the ``rti-nmpc`` command line: scenario TOML files and damaged logs.

    python tests/fuzz_cli.py --scenarios 1000 --logs 200 [--seed 12] [--workdir DIR]

Scenario files are the built-ins mutated as text (bytes flipped, lines cut, duplicated or
swapped, number literals replaced by hostile ones, garbage inserted) or as parsed TOML (a
value replaced by one of another type or an absurd magnitude, a key removed, renamed or
added, a table duplicated). Each goes through ``load_scenario``; a file that loads is then
run by ``rti-nmpc sim FILE --duration D -q`` for a few samples, one that does not through
``rti-nmpc sim FILE -q``, which must exit 2 with one line on stderr.

Damaged logs are a short simulation's ``.npz`` and ``.csv`` and a small synthetic MAVLink
``.tlog``, damaged byte-wise (truncated, emptied, bits flipped, garbage appended) or, for the
``.npz``, rebuilt with wrong shapes, dtypes, missing arrays or bad metadata. Each goes through
the readers (``sim.log.read_log``, ``identify.logs.read_any``) and the CLI (``plot`` for
our logs, ``identify --log`` for all).

A *failure* is any exception other than our error types (:class:`rti_nmpc.RtiNmpcError`,
which every loader raises), a CLI exit code other than 0/2, a failing CLI that prints other
than one ``rti-nmpc...: error:`` line, or a case that runs longer than ``--case-timeout``.
The script prints the counts and each failure, and exits 1 if there was one. The test suite
runs it with a fixed seed and a small count (``tests/sim/test_sim_fuzz.py``).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import re
import signal
import struct
import sys
import tempfile
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

from rti_nmpc.errors import RtiNmpcError  # noqa: E402

try:  # the identification's own error type (bridge needs pymavlink)
    from identify.fit import IdentifyError
except ImportError:  # pragma: no cover - without pymavlink

    class IdentifyError(Exception):  # type: ignore[no-redef]
        """Placeholder: no identification without pymavlink."""


OUR_ERRORS: tuple[type[Exception], ...] = (RtiNmpcError, IdentifyError)
from cli.main import main as cli_main  # noqa: E402
from rti_nmpc.tomlfile import loads_toml  # noqa: E402
from sim.log import SimLog, read_log  # noqa: E402
from sim.scenario import SCENARIO_DIR, builtin_scenarios, load_scenario  # noqa: E402

HOSTILE: tuple[Any, ...] = (
    0,
    -1,
    1,
    10**9,
    -(10**9),
    2**63 - 1,
    0.0,
    -0.0,
    1e-7,
    1e-300,
    1e9,
    -1e9,
    1e300,
    -1e300,
    math.nan,
    math.inf,
    -math.inf,
    "x",
    "",
    "circle",
    "nmpc",
    True,
    False,
    [],
    [1],
    [1.0, 2.0],
    [1, 2, 3],
    [0.0] * 8,
    [[1, 2, 3]],
    [[1.0, 2.0, 3.0], [2.0, 0.0, 1.0]],
    {},
    {"a": 1},
    {"kind": "circle"},
    date(2020, 1, 1),
)
HOSTILE_LITERALS = (
    "0",
    "-1",
    "1e9",
    "-1e9",
    "1e-7",
    "1e300",
    "nan",
    "inf",
    "-inf",
    "9223372036854775807",
    '"x"',
    "[]",
    "{}",
    "true",
    "1979-05-27",
    "[1, [2]]",
)
LOG_CASE_KINDS = ("npz", "csv", "tlog")


# -- a minimal TOML writer (for structurally mutated scenarios) ---------------------------------
def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k, ensure_ascii=False)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, date):
        return v.isoformat()
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return json.dumps(str(v))


def to_toml(data: dict[str, Any], prefix: str = "") -> str:
    """TOML text of ``data`` (tables, arrays of tables, inline values)."""
    lines: list[str] = []
    nested: list[tuple[str, Any]] = []
    for k, v in data.items():
        if isinstance(v, dict) or (
            isinstance(v, list) and v and all(isinstance(x, dict) for x in v)
        ):
            nested.append((k, v))
        else:
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    out = "\n".join(lines) + ("\n" if lines else "")
    for k, v in nested:
        name = f"{prefix}{_toml_key(k)}"
        if isinstance(v, dict):
            out += f"\n[{name}]\n" + to_toml(v, name + ".")
        else:
            for item in v:
                out += f"\n[[{name}]]\n" + to_toml(item, name + ".")
    return out


# -- scenario mutations ---------------------------------------------------------------------------
def _paths(obj: Any, here: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield (*here, k)
            yield from _paths(v, (*here, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield (*here, i)
            yield from _paths(v, (*here, i))


def _parent(obj: Any, path: tuple[Any, ...]) -> Any:
    for p in path[:-1]:
        obj = obj[p]
    return obj


def _hostile(rng: np.random.Generator, old: Any) -> Any:
    r = rng.random()
    if isinstance(old, (int, float)) and not isinstance(old, bool) and r < 0.35:
        scale = 10.0 ** rng.uniform(-9, 9) * (1 if rng.random() < 0.8 else -1)
        v = float(old) * scale if old else scale
        return int(v) if isinstance(old, int) and abs(v) < 2**62 else v
    if isinstance(old, list) and old and r < 0.5:  # same array, one entry changed or shortened
        new = list(old)
        if rng.random() < 0.5:
            new.pop(int(rng.integers(len(new))))
        else:
            new[int(rng.integers(len(new)))] = HOSTILE[int(rng.integers(len(HOSTILE)))]
        return new
    return HOSTILE[int(rng.integers(len(HOSTILE)))]


def mutate_struct(rng: np.random.Generator, data: dict[str, Any]) -> dict[str, Any]:
    """One to three structural mutations of a parsed scenario (a deep copy)."""
    import copy

    d: dict[str, Any] = copy.deepcopy(data)
    for _ in range(int(rng.integers(1, 4))):
        paths = list(_paths(d))
        if not paths:
            d["scenario"] = {}
            continue
        path = paths[int(rng.integers(len(paths)))]
        parent = _parent(d, path)
        key = path[-1]
        op = rng.random()
        if op < 0.55:
            parent[key] = _hostile(rng, parent[key])
        elif op < 0.7 and isinstance(parent, dict):
            del parent[key]
        elif op < 0.8 and isinstance(parent, dict):
            parent[f"{key}x" if rng.random() < 0.5 else "extra"] = parent[key]
        elif op < 0.87 and isinstance(parent, dict):
            parent[str(key)[:-1] or "k"] = parent.pop(key)
        elif op < 0.94:
            tab = d.setdefault(
                ["path", "controller", "plant", "initial", "timing", "scenario"][
                    int(rng.integers(6))
                ],
                {},
            )
            if isinstance(tab, dict):
                choices: list[tuple[str, list[Any]]] = [
                    ("kind", ["circle", "sine", "line", "helix", "lemniscate", "waypoints"]),
                    ("kind", ["nmpc", "sqp", "lbsc", "pid"]),
                    ("horizon", [1, 2, 50, 500, 501]),
                    ("dt_s", [1e-7, 1e-3, 0.5, 10.0, 1e9]),
                    ("duration_s", [1e-9, 0.1, 1e6, 1e9]),
                    ("substeps", [1, 1000, 1001, 10**9]),
                    ("delay_s", [0.0, 0.3, 5.0, 1e6, [0.1, 0.2]]),
                    ("gusts", [[{"axis": "q"}], [{"duration_s": 1e9}], {}]),
                    ("osqp", [{"max_iter": 10**9}, {"eps_abs": 0.0}, {"alpha": 3.0}, 1]),
                ]
                k, vals = choices[int(rng.integers(len(choices)))]
                tab[k] = vals[int(rng.integers(len(vals)))]
        elif isinstance(parent, list):
            parent.append(parent[key])
        else:
            d["obstacles"] = [{"center_m": [1.0, 0.0], "radius_m": _hostile(rng, 0.25)}]
    return d


_NUMBER = re.compile(rb"(?<![\w.])-?\d+(\.\d+)?([eE][-+]?\d+)?")


def mutate_text(rng: np.random.Generator, text: bytes) -> bytes:
    """One to three byte- or line-level mutations of a scenario file."""
    b = bytearray(text)
    for _ in range(int(rng.integers(1, 4))):
        op = int(rng.integers(9))
        lines = bytes(b).split(b"\n")
        if op == 0 and b:  # flip bytes
            for i in rng.integers(0, len(b), int(rng.integers(1, 6))):
                b[int(i)] ^= int(rng.integers(1, 256))
        elif op == 1 and b:  # truncate
            del b[int(rng.integers(len(b))) :]
        elif op == 2 and lines:  # delete a line
            del lines[int(rng.integers(len(lines)))]
            b = bytearray(b"\n".join(lines))
        elif op == 3 and lines:  # duplicate a line
            i = int(rng.integers(len(lines)))
            lines.insert(i, lines[i])
            b = bytearray(b"\n".join(lines))
        elif op == 4:  # insert garbage
            i = int(rng.integers(len(b) + 1))
            junk = bytes(rng.integers(0, 256, int(rng.integers(1, 12)), dtype=np.uint8))
            b[i:i] = junk
        elif op == 5:  # replace a number literal
            nums = list(_NUMBER.finditer(bytes(b)))
            if nums:
                m = nums[int(rng.integers(len(nums)))]
                lit = HOSTILE_LITERALS[int(rng.integers(len(HOSTILE_LITERALS)))].encode()
                b[m.start() : m.end()] = lit
        elif op == 6 and len(lines) > 1:  # swap two lines
            i, j = (int(x) for x in rng.integers(0, len(lines), 2))
            lines[i], lines[j] = lines[j], lines[i]
            b = bytearray(b"\n".join(lines))
        elif op == 7:  # break the syntax
            i = int(rng.integers(len(b) + 1))
            b[i:i] = [b"[", b"=", b'"', b"]]", b"\x00", b"\xff\xfe", b"[[obstacles]]\n"][
                int(rng.integers(7))
            ]
        else:  # equals to colon, or a table header renamed
            s = bytes(b)
            b = bytearray(
                s.replace(b" = ", b": ", 1) if rng.random() < 0.5 else s.replace(b"[", b"[x", 1)
            )
    return bytes(b)


# -- the checks -----------------------------------------------------------------------------------
class CaseTimeout(Exception):
    """A case ran longer than its time limit."""


@contextlib.contextmanager
def time_limit(seconds: float) -> Iterator[None]:
    """Raise :class:`CaseTimeout` in the main thread after ``seconds`` (SIGALRM)."""
    if seconds <= 0 or not hasattr(signal, "SIGALRM"):
        yield
        return

    def on_alarm(signum: int, frame: Any) -> None:
        raise CaseTimeout(f"still running after {seconds:g} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def run_cli(argv: list[str]) -> tuple[int, str]:
    """``rti-nmpc argv``: (exit code, stderr); stdout is discarded."""
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        try:
            rc = int(cli_main(argv))
        except SystemExit as exc:  # argparse on --help etc.
            rc = int(exc.code) if isinstance(exc.code, int) else 2
    return rc, err.getvalue()


def _cli_problem(rc: int, err: str) -> str | None:
    if rc not in (0, 2):
        return f"exit code {rc}: {err.strip()[-300:]}"
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    if "Traceback" in err:
        return "traceback on stderr: " + err.strip()[-300:]
    if rc == 2:
        errs = [ln for ln in lines if re.match(r"^rti-nmpc( \w+)?: error: ", ln)]
        if len(errs) != 1:
            return f"exit 2 without exactly one error line: {lines[-3:]}"
    return None


@dataclass
class Report:
    """Counts and failures of a fuzz run."""

    counts: Counter[str] = field(default_factory=Counter)
    failures: list[tuple[str, str]] = field(default_factory=list)
    seconds: float = 0.0

    def fail(self, case: str, why: str) -> None:
        self.failures.append((case, why))

    def summary(self) -> str:
        keys = ", ".join(f"{k} {v}" for k, v in sorted(self.counts.items()))
        return f"{keys}; failures {len(self.failures)}; {self.seconds:.0f} s"


def _guard(report: Report, case: str, timeout_s: float, fn: Callable[[], None]) -> None:
    try:
        with time_limit(timeout_s):
            fn()
    except CaseTimeout as exc:
        report.fail(case, f"hang: {exc}")
    except Exception as exc:  # the point of the fuzzer: anything unexpected is a failure
        tb = traceback.format_exception(type(exc), exc, exc.__traceback__)
        report.fail(case, f"{type(exc).__name__}: {exc} [{tb[-2].strip()[:200]}]")


def check_scenario(path: Path, report: Report, run_samples: int, timeout_s: float) -> None:
    """Load ``path``; run it for ``run_samples`` samples if it loads, else expect exit 2."""

    def body() -> None:
        try:
            sc = load_scenario(path)
        except RtiNmpcError:
            report.counts["scenario refused"] += 1
            rc, err = run_cli(["sim", str(path), "-q"])
            if rc != 2:
                report.fail(str(path), f"loader refused it but the CLI returned {rc}")
            problem = _cli_problem(rc, err)
            if problem:
                report.fail(str(path), problem)
            return
        report.counts["scenario loaded"] += 1
        duration = min(sc.duration_s, run_samples * sc.dt_s)
        rc, err = run_cli(["sim", str(path), "--duration", repr(duration), "-q"])
        problem = _cli_problem(rc, err)
        if problem:
            report.fail(str(path), problem)
        else:
            report.counts["scenario ran" if rc == 0 else "scenario run refused"] += 1

    _guard(report, str(path), timeout_s, body)


def make_scenarios(rng: np.random.Generator, n: int, out: Path) -> list[Path]:
    """``n`` mutated scenario files in ``out`` (half text-, half structure-mutated)."""
    texts = {name: (SCENARIO_DIR / f"{name}.toml").read_bytes() for name in builtin_scenarios()}
    datas = {name: loads_toml(t.decode()) for name, t in texts.items()}
    names = sorted(texts)
    files = []
    for i in range(n):
        name = names[int(rng.integers(len(names)))]
        p = out / f"s{i:05d}-{name}.toml"
        if rng.random() < 0.5:
            p.write_bytes(mutate_text(rng, texts[name]))
        else:
            p.write_text(to_toml(mutate_struct(rng, datas[name])))
        files.append(p)
    return files


# -- damaged logs ---------------------------------------------------------------------------------
def synthetic_tlog(path: Path, seconds: float = 12.0) -> bool:
    """A small MAVLink .tlog (heartbeats, LOCAL_POSITION_NED, ATTITUDE, velocity setpoints);
    False when pymavlink is missing."""
    try:
        from bridge.mavlink_io import mavutil_v2
    except ImportError:
        return False
    mavlink = mavutil_v2().mavlink
    veh = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    wall0, dt = 1.7e9, 0.02
    v = np.zeros(3)
    with path.open("wb") as fh:

        def w(t: float, mav: Any, msg: Any) -> None:
            fh.write(struct.pack(">Q", int((wall0 + t) * 1e6)) + msg.pack(mav))

        for k in range(int(seconds / dt)):
            t = k * dt
            cmd = np.array([0.5 * np.sign(np.sin(0.8 * t)), 0.3 * np.sign(np.cos(0.6 * t)), 0.0])
            v += dt / 0.7 * (1.2 * cmd - v)
            if k % 50 == 0:
                w(t, veh, veh.heartbeat_encode(2, 3, 217, 4, 4))
            tbm = round(t * 1000)
            w(t, veh, veh.attitude_encode(tbm, 0, 0, 0.0, 0, 0, 0.0))
            w(t, veh, veh.local_position_ned_encode(tbm, 0, 0, -5, v[0], v[1], v[2]))
            if k % 5 == 0:
                w(
                    t + 0.001,
                    gcs,
                    gcs.set_position_target_local_ned_encode(
                        0, 1, 1, 1, 0b0000_0111_1100_0111, 0, 0, 0, *cmd, 0, 0, 0, 0, 0
                    ),
                )
    return True


def _npz_variants(rng: np.random.Generator, log: SimLog, out: Path, i: int) -> Path:
    """An .npz that is a valid zip with damaged contents (shapes, dtypes, keys, metadata)."""
    arrays: dict[str, Any] = {
        name: getattr(log, name)
        for name in ("t", "state", "measured", "reference", "input", "V", "vdot", "status")
    }
    meta: Any = json.dumps({"name": "fz", "dt_s": 0.1, "u_max": 1.0, "obstacles": []})
    op = int(rng.integers(8))
    key = list(arrays)[int(rng.integers(len(arrays)))]
    if op == 0:
        arrays.pop(key)
    elif op == 1:
        arrays[key] = np.asarray(arrays[key]).reshape(-1)[: int(rng.integers(0, 40))]
    elif op == 2:
        arrays[key] = np.full(np.shape(arrays[key]), "abc")
    elif op == 3:
        meta = ["not", "a", "dict"] if rng.random() < 0.5 else "{broken json"
    elif op == 4:
        meta = json.dumps({"name": 5, "dt_s": "x", "u_max": [1], "obstacles": [{"center_m": 1}]})
    elif op == 5:
        arrays["t"] = np.zeros(())
    elif op == 6:
        arrays[key] = (
            np.asarray(arrays[key], dtype=float) * np.nan if key != "status" else arrays[key]
        )
    else:
        arrays = {k: v[:0] for k, v in arrays.items()}
    p = out / f"l{i:05d}-struct.npz"
    np.savez(p, meta=np.array(meta), **arrays)
    return p


def _bytes_damage(rng: np.random.Generator, blob: bytes) -> bytes:
    b = bytearray(blob)
    op = int(rng.integers(5))
    if op == 0:
        return b""
    if op == 1:
        return bytes(b[: int(rng.integers(1, max(2, len(b))))])
    if op == 2:
        for j in rng.integers(0, len(b), int(rng.integers(1, 50))):
            b[int(j)] ^= 1 << int(rng.integers(8))
        return bytes(b)
    if op == 3:
        return bytes(b) + bytes(rng.integers(0, 256, int(rng.integers(1, 500)), dtype=np.uint8))
    i = int(rng.integers(len(b)))
    j = min(len(b), i + int(rng.integers(1, 2000)))
    return bytes(b[:i] + b[j:])


def make_logs(rng: np.random.Generator, n: int, out: Path) -> list[tuple[str, Path]]:
    """``n`` damaged logs (kind, path), the three kinds in turn."""
    seed_dir = out / "seed"
    seed_dir.mkdir(parents=True, exist_ok=True)
    rc, err = run_cli(["sim", "sine-gust", "--duration", "4", "--out", str(seed_dir), "-q"])
    if rc != 0:
        raise RuntimeError(f"cannot make the seed log: {err}")
    npz, csv = seed_dir / "sine-gust.npz", seed_dir / "sine-gust.csv"
    tlog = seed_dir / "flight.tlog"
    have_tlog = synthetic_tlog(tlog)
    seed_log = SimLog.load(npz)
    kinds = [k for k in LOG_CASE_KINDS if k != "tlog" or have_tlog]
    blobs = {"npz": npz.read_bytes(), "csv": csv.read_bytes()}
    if have_tlog:
        blobs["tlog"] = tlog.read_bytes()
    files = []
    for i in range(n):
        kind = kinds[i % len(kinds)]
        if kind == "npz" and rng.random() < 0.4:
            files.append((kind, _npz_variants(rng, seed_log, out, i)))
            continue
        p = out / f"l{i:05d}.{kind}"
        data = blobs[kind]
        if kind == "csv" and rng.random() < 0.5:  # line-level damage: cut, garbled cells
            lines = data.decode().splitlines(keepends=True)
            cut = int(rng.integers(1, len(lines)))
            tail = lines[cut][: int(rng.integers(0, len(lines[cut]) + 1))]
            body = lines[:cut] + [tail]
            if rng.random() < 0.5 and len(body) > 2:
                j = int(rng.integers(1, len(body)))
                body[j] = body[j].replace(",", ",x", 1).replace("0", "", 2)
            p.write_text("".join(body))
        else:
            p.write_bytes(_bytes_damage(rng, data))
        files.append((kind, p))
    return files


def check_log(kind: str, path: Path, report: Report, timeout_s: float, plot: bool) -> None:
    """Read a damaged log with our readers and the CLI (plot / identify --log)."""

    def body() -> None:
        from identify.logs import read_any

        loaded = False
        if kind in ("npz", "csv"):
            try:
                log = read_log(path)
                loaded = True
                from sim.metrics import compute_metrics

                compute_metrics(log)
            except RtiNmpcError:
                pass
            report.counts[f"log {kind} read" if loaded else f"log {kind} refused"] += 1
            if plot or not loaded:
                rc, err = run_cli(["plot", str(path), "--out", str(path.parent / "fig")])
                problem = _cli_problem(rc, err)
                if problem:
                    report.fail(str(path), "plot: " + problem)
        elif plot:  # a flight log: plot draws the flight review (identify.review)
            rc, err = run_cli(["plot", str(path), "--out", str(path.parent / "fig")])
            problem = _cli_problem(rc, err)
            if problem:
                report.fail(str(path), "plot: " + problem)
            report.counts[f"log {kind} plot {'ok' if rc == 0 else 'refused'}"] += 1
        try:
            read_any(path)
            report.counts[f"log {kind} identify-read"] += 1
        except OUR_ERRORS:
            report.counts[f"log {kind} identify-refused"] += 1
        rc, err = run_cli(["identify", "--log", str(path)])
        problem = _cli_problem(rc, err)
        if problem:
            report.fail(str(path), "identify: " + problem)

    _guard(report, str(path), timeout_s, body)


def fuzz(
    n_scenarios: int,
    n_logs: int,
    seed: int,
    workdir: Path,
    *,
    run_samples: int = 20,
    plot_loaded: bool = True,
    timeout_s: float = 60.0,
    progress: Callable[[str], None] | None = None,
) -> Report:
    """Make and check ``n_scenarios`` scenario files and ``n_logs`` damaged logs in ``workdir``."""
    import warnings

    rng = np.random.default_rng(seed)
    report = Report()
    t0 = time.perf_counter()
    sdir, ldir = workdir / "scenarios", workdir / "logs"
    sdir.mkdir(parents=True, exist_ok=True)
    ldir.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # matplotlib/numpy warnings on absurd data are fine
        for k, p in enumerate(make_scenarios(rng, n_scenarios, sdir)):
            check_scenario(p, report, run_samples, timeout_s)
            if progress is not None and (k + 1) % 100 == 0:
                progress(f"{k + 1} scenario files: {report.summary()}")
        for k, (kind, p) in enumerate(make_logs(rng, n_logs, ldir)):
            check_log(kind, p, report, timeout_s, plot_loaded)
            if progress is not None and (k + 1) % 50 == 0:
                progress(f"{k + 1} logs: {report.summary()}")
    report.counts["scenario files"] = n_scenarios
    report.counts["damaged logs"] = n_logs
    report.seconds = time.perf_counter() - t0
    return report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="fuzz the rti-nmpc file inputs (see the docstring)")
    ap.add_argument("--scenarios", type=int, default=1000, help="mutated scenario files")
    ap.add_argument("--logs", type=int, default=200, help="damaged logs (npz, csv, tlog)")
    ap.add_argument("--seed", type=int, default=12)
    ap.add_argument("--run-samples", type=int, default=20, help="samples run per loaded file")
    ap.add_argument("--case-timeout", type=float, default=60.0, help="s per case before 'hang'")
    ap.add_argument("--workdir", type=Path, default=None, help="keep the files here")
    args = ap.parse_args(argv)
    ctx: Any = (
        contextlib.nullcontext(str(args.workdir))
        if args.workdir
        else tempfile.TemporaryDirectory(prefix="rti-nmpc-fuzz-")
    )
    with ctx as wd:
        report = fuzz(
            args.scenarios,
            args.logs,
            args.seed,
            Path(wd),
            run_samples=args.run_samples,
            timeout_s=args.case_timeout,
            progress=lambda s: print(s, file=sys.stderr, flush=True),
        )
    print(report.summary())
    for case, why in report.failures:
        print(f"FAIL {case}: {why}")
    return 1 if report.failures else 0


if __name__ == "__main__":
    sys.exit(main())

# mypy: disable-error-code="no-untyped-def"
"""How the optional compiled kernels of the hot path (numba) are built, cached and warmed up;
the numpy path stays the reference.

At N = 7 the controller's arrays are tiny and the cost of a step is dominated by the
per-call overhead of numpy operations (about 1-3 us each on our machines). numba is a
regular dependency: the preparation's linearization, the stability row and the
projection run as compiled loops, and the RTI phases call OSQP's C API from compiled code
(:mod:`rti_nmpc.osqp_capi`). Where numba cannot be loaded, the vectorized numpy / plain-float
versions in :mod:`rti_nmpc.model` and :mod:`rti_nmpc.lyapunov` (the reference) are used and
:func:`announce_fallback` says so once (WARNING); likewise when the C API cannot be used.
Both compute the same numbers (tests compare them); ``NmpcConfig.kernels`` selects
(``"auto"``: numba if importable).

The shooting controllers' kernels (linearization, stability row, projection, the RTI
controller's fused phases) are all in :mod:`rti_nmpc.rti_kernels`: numba's cache checks only a
kernel's own file, so a kernel and every kernel it calls live in one file. They take their
structured arguments as the typed packs of :mod:`rti_nmpc.packs`, passed as plain tuples
(:func:`as_kernel_arg`); small kernels called from kernels are inlined (:func:`jit_helper`).

Compilation happens once per machine: the first controller built compiles every kernel
(15-20 s) and numba caches the machine code. Before it does, :func:`warm_up` logs
:data:`COMPILE_MESSAGE` once at INFO on the ``rti_nmpc.kernels`` logger (the core prints
nothing itself; the ``rti-nmpc`` CLI shows it on stderr). Where the cache lives (numba's own
order): ``$NUMBA_CACHE_DIR`` if set and writable, else ``__pycache__`` next to this file, else,
for a read-only install, numba's user cache directory (``$XDG_CACHE_HOME/numba`` or
``~/.cache/numba``); when none of those is writable, ``<tempdir>/rti-nmpc-numba-<user>``; and
failing that the kernels are compiled in every process (not cached).
"""

from __future__ import annotations

import getpass
import logging
import os
import tempfile
from typing import Any

#: why numba could not be loaded (None: it was); the numpy reference path is used then
NUMBA_PROBLEM: str | None = None
try:  # pragma: no cover - exercised when numba is installed
    import numba

    HAVE_NUMBA = True
except Exception as exc:  # pragma: no cover - not installed, or a broken llvmlite/numpy pair
    numba = None  # type: ignore[assignment]
    HAVE_NUMBA = False
    NUMBA_PROBLEM = f"{type(exc).__name__}: {exc}"


log = logging.getLogger(__name__)

#: what :func:`warm_up` logs (INFO, ``rti_nmpc.kernels``) before compiling the kernels
COMPILE_MESSAGE = "compiling the controller kernels, first run only (about 15 s; cached after)"

#: every compiled kernel of the core that Python calls (numba dispatchers), for
#: :func:`cache_is_cold`
KERNELS: list[Any] = []
#: the kernels inlined into their compiled callers (:func:`jit_helper`: no cache entry of
#: their own)
HELPERS: list[Any] = []
#: the kernels of the path taken only where OSQP's C API cannot be called from compiled code
#: (:func:`jit_without_capi`): compiled by :func:`warm_up` there only
WITHOUT_CAPI: list[Any] = []


def _fallback_cache_dir() -> str:
    """``<tempdir>/rti-nmpc-numba-<user>``: the cache when no numba locator is writable."""
    try:
        user = getpass.getuser()
    except (KeyError, OSError):  # no user name (a container's anonymous uid)
        user = str(os.getuid()) if hasattr(os, "getuid") else "user"
    return os.path.join(tempfile.gettempdir(), f"rti-nmpc-numba-{user}")


def _jit(fn: Any, without_capi: bool = False, **options: Any) -> Any:
    if not HAVE_NUMBA:
        return fn
    try:
        kernel = numba.njit(cache=True, nogil=True, **options)(fn)
    except RuntimeError:  # "cannot cache function ...: no locator available" (read-only)
        numba.config.CACHE_DIR = _fallback_cache_dir()  # type: ignore[attr-defined]
        try:
            kernel = numba.njit(cache=True, nogil=True, **options)(fn)
        except RuntimeError:  # not even the temp dir is writable: compile in every process
            kernel = numba.njit(nogil=True, **options)(fn)
    if without_capi:
        WITHOUT_CAPI.append(kernel)
    else:
        (HELPERS if options.get("inline") == "always" else KERNELS).append(kernel)
    return kernel


def jit_without_capi(fn: Any) -> Any:
    """Decorator for a kernel of the path taken where the phases cannot call OSQP's C API
    (:mod:`rti_nmpc.capi_kernels`): compiled like :func:`jit_kernel`, but warmed up (and
    checked by :func:`cache_is_cold`) only where that path is the one taken."""
    return _jit(fn, without_capi=True)


def jit_helper(fn: Any) -> Any:
    """Decorator for a small kernel called from other kernels: compiled like
    :func:`jit_kernel` and inlined into its compiled callers at numba's IR level (a call would
    pass every array of a packed argument and count its references, per call)."""
    return _jit(fn, inline="always")


def cache_dirs() -> list[str]:
    """The directories numba caches the core's kernels in (empty without numba or cache)."""
    out: list[str] = []
    for k in KERNELS:
        path = getattr(getattr(k, "_cache", None), "_cache_path", None)
        if isinstance(path, str) and path not in out:
            out.append(path)
    return out


def cache_is_cold(capi: bool = True) -> bool:
    """True when some kernel has no valid cache entry yet (it will be compiled, not loaded:
    no index, or one written for another version of the source); the kernels of the path
    without OSQP's C API count only when ``not capi``. Reads numba's cache index; where that
    cannot be read (not cached, another numba layout), assumes cold."""
    for k in KERNELS if capi else [*KERNELS, *WITHOUT_CAPI]:
        try:
            if not k._cache._cache_file._load_index():  # {} when missing or stale
                return True
        except Exception:  # numba internals: any failure means "do not know"
            return True
    return False


#: what :func:`announce_fallback` logs (WARNING, once per process) for each slower path
FALLBACK_MESSAGES = {
    "numba": "numba could not be loaded ({why}): the controller runs its numpy reference path "
    "(about 2-3x slower per step); reinstall numba (pip install --force-reinstall numba)",
    "capi": "OSQP's C API cannot be called from the compiled kernels here ({why}): they call "
    "OSQP through its Python interface (a few microseconds slower per step)",
}
_FALLBACKS_SAID: set[str] = set()


def announce_fallback(which: str, why: str) -> None:
    """Log (WARNING, ``rti_nmpc.kernels``) once per process that a slower path is taken:
    ``which`` is ``"numba"`` (no compiled kernels) or ``"capi"`` (no OSQP C calls from them)."""
    if which in _FALLBACKS_SAID:
        return
    _FALLBACKS_SAID.add(which)
    log.warning(FALLBACK_MESSAGES[which].format(why=why))


def announce_compile(capi: bool = True) -> None:
    """Log :data:`COMPILE_MESSAGE` (once per process) if the kernels are about to compile
    (``capi``: the phases call OSQP's C API, see :func:`cache_is_cold`)."""
    global _ANNOUNCED
    if not HAVE_NUMBA or _ANNOUNCED:
        return
    _ANNOUNCED = True
    if cache_is_cold(capi):
        log.info(COMPILE_MESSAGE)


_ANNOUNCED = False


#: decorator for a kernel of another core module: compiled when numba is installed
jit_kernel = _jit


def as_kernel_arg(pack: tuple[Any, ...]) -> tuple[Any, ...]:
    """A typed pack (a NamedTuple of :mod:`rti_nmpc.packs`, NamedTuples nested in it
    included) as the kernels take it: plain tuples of its fields, in order. Numba types a
    plain tuple in C but a NamedTuple field by field in Python (about 0.1 us a field per
    call); the kernels rebuild the NamedTuple (``Linearization(*lin)``), which costs nothing
    compiled."""
    return tuple(as_kernel_arg(f) if isinstance(f, tuple) else f for f in pack)


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel now, so that no control step pays
    the JIT cost: a tiny controller (horizon 2) is built and stepped through the loop's paths
    (:func:`rti_nmpc.warmup.step_tiny_controllers`), so the kernels get exactly the argument
    types the controllers use. Once per process; a no-op without numba."""
    global _WARM
    if not HAVE_NUMBA or _WARM:
        return
    _WARM = True  # (the tiny controller's own construction calls warm_up: it returns here)
    try:
        # imported here: the controllers import this module (a module-level import would cycle)
        from .capi_kernels import CAPI
        from .warmup import step_tiny_controllers

        announce_compile(CAPI)

        step_tiny_controllers()
    except BaseException:
        _WARM = False
        raise


_WARM = False

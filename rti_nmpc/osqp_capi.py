"""OSQP's C API, called directly: set up through ctypes, then updated and solved from the
compiled phase kernels (:mod:`rti_nmpc.rti_kernels`) without a Python crossing.

The ``osqp`` wheel's extension module (``osqp.ext_builtin``) exports OSQP 1.x's C functions
(``osqp_setup``, ``osqp_update_data_vec``, ``osqp_update_data_mat``, ``osqp_warm_start``,
``osqp_solve``, ``osqp_update_rho``, ``osqp_cleanup``) and ships the public headers its
structs are declared in (``osqp/codegen/codegen_src/inc/public/osqp_api_types.h``).
:class:`CSolver` owns one ``OSQPSolver*`` made by ``osqp_setup`` from the structs below, and
exposes the fields the hot path reads (status, iterations, residual, the solution vectors,
rho) as numpy views of OSQP's own memory, for the kernels
(:class:`~rti_nmpc.packs.SolverHandle`); its methods mirror the extension object's
(``update_data_vec``, ``solve``, ``info``, ``solution``, ...), so
:class:`~rti_nmpc.qp.ShootingQp`'s generic path drives it the same way.

The struct layout is checked once against the extension's own view of the default settings
(:func:`layout_problem`); where it does not match (another OSQP build: float, long indices,
packed settings, a changed struct), or the symbols are missing, :func:`available` is False and
the QP uses the ``osqp`` Python interface, as before. No numba here: the kernels declare the
C functions by name (numba resolves them in the library :func:`library_path` names, which
:func:`load_for_kernels` makes visible to numba's linker).
"""

from __future__ import annotations

import ctypes
import weakref
from functools import cache
from typing import Any, NamedTuple

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from .errors import RtiNmpcError
from .packs import SolverHandle

try:
    import osqp.ext_builtin as _ext
except ImportError:  # pragma: no cover - osqp is a dependency; another build may lack it
    _ext = None

Array = NDArray[np.float64]
_I = ctypes.c_int32  # OSQPInt without OSQP_USE_LONG (checked in layout_problem)
_F = ctypes.c_double
_E = ctypes.c_int  # enums


class _Csc(ctypes.Structure):
    """``OSQPCscMatrix``."""

    _fields_ = [
        ("m", _I),
        ("n", _I),
        ("p", ctypes.POINTER(_I)),
        ("i", ctypes.POINTER(_I)),
        ("x", ctypes.POINTER(_F)),
        ("nzmax", _I),
        ("nz", _I),
        ("owned", _I),
    ]


class _Settings(ctypes.Structure):
    """``OSQPSettings`` (not packed)."""

    _fields_ = [
        ("device", _I),
        ("linsys_solver", _E),
        ("allocate_solution", _I),
        ("verbose", _I),
        ("profiler_level", _I),
        ("warm_starting", _I),
        ("scaling", _I),
        ("polishing", _I),
        ("rho", _F),
        ("rho_is_vec", _I),
        ("sigma", _F),
        ("alpha", _F),
        ("cg_max_iter", _I),
        ("cg_tol_reduction", _I),
        ("cg_tol_fraction", _F),
        ("cg_precond", _E),
        ("adaptive_rho", _I),
        ("adaptive_rho_interval", _I),
        ("adaptive_rho_fraction", _F),
        ("adaptive_rho_tolerance", _F),
        ("max_iter", _I),
        ("eps_abs", _F),
        ("eps_rel", _F),
        ("eps_prim_inf", _F),
        ("eps_dual_inf", _F),
        ("scaled_termination", _I),
        ("check_termination", _I),
        ("check_dualgap", _I),
        ("time_limit", _F),
        ("delta", _F),
        ("polish_refine_iter", _I),
    ]


class _Info(ctypes.Structure):
    """``OSQPInfo``."""

    _fields_ = [
        ("status", ctypes.c_char * 32),
        ("status_val", _I),
        ("status_polish", _I),
        ("obj_val", _F),
        ("dual_obj_val", _F),
        ("prim_res", _F),
        ("dual_res", _F),
        ("duality_gap", _F),
        ("iter", _I),
        ("rho_updates", _I),
        ("rho_estimate", _F),
        ("setup_time", _F),
        ("solve_time", _F),
        ("update_time", _F),
        ("polish_time", _F),
        ("run_time", _F),
        ("primdual_int", _F),
        ("rel_kkt_error", _F),
    ]


class _Solution(ctypes.Structure):
    """``OSQPSolution``."""

    _fields_ = [
        ("x", ctypes.POINTER(_F)),
        ("y", ctypes.POINTER(_F)),
        ("prim_inf_cert", ctypes.POINTER(_F)),
        ("dual_inf_cert", ctypes.POINTER(_F)),
    ]


class _Solver(ctypes.Structure):
    """``OSQPSolver``."""

    _fields_ = [
        ("settings", ctypes.POINTER(_Settings)),
        ("solution", ctypes.POINTER(_Solution)),
        ("info", ctypes.POINTER(_Info)),
        ("work", ctypes.c_void_p),
    ]


_P_F = ctypes.POINTER(_F)
_SIGNATURES: dict[str, tuple[Any, list[Any]]] = {
    "osqp_set_default_settings": (None, [ctypes.POINTER(_Settings)]),
    "osqp_setup": (
        _I,
        [
            ctypes.POINTER(ctypes.POINTER(_Solver)),
            ctypes.POINTER(_Csc),
            _P_F,
            ctypes.POINTER(_Csc),
            _P_F,
            _P_F,
            _I,
            _I,
            ctypes.POINTER(_Settings),
        ],
    ),
    "osqp_cleanup": (_I, [ctypes.c_void_p]),
    "osqp_solve": (_I, [ctypes.c_void_p]),
    "osqp_update_data_vec": (_I, [ctypes.c_void_p, _P_F, _P_F, _P_F]),
    "osqp_update_data_mat": (
        _I,
        [ctypes.c_void_p, _P_F, ctypes.c_void_p, _I, _P_F, ctypes.c_void_p, _I],
    ),
    "osqp_warm_start": (_I, [ctypes.c_void_p, _P_F, _P_F]),
    "osqp_update_rho": (_I, [ctypes.c_void_p, _F]),
    "osqp_update_settings": (_I, [ctypes.c_void_p, ctypes.POINTER(_Settings)]),
}


class CApiError(RtiNmpcError, RuntimeError):
    """An OSQP C call returned an error code (set-up with bad data, a failed update), or its
    arguments were refused before the call (wrong sizes, an unknown setting)."""


def library_path() -> str | None:
    """The shared library that exports OSQP's C API (the ``osqp`` wheel's extension)."""
    return None if _ext is None else str(_ext.__file__)


@cache
def _lib() -> ctypes.CDLL | None:
    path = library_path()
    if path is None:
        return None
    try:
        lib = ctypes.CDLL(path)
        for name, (res, args) in _SIGNATURES.items():
            fn = getattr(lib, name)
            fn.restype = res
            fn.argtypes = args
    except (OSError, AttributeError):
        return None
    return lib


@cache
def layout_problem() -> str | None:
    """Why the C API cannot be used here (None when it can): the library or a symbol is
    missing, or the default settings OSQP writes into our ``OSQPSettings`` do not read back as
    the extension's own defaults (another struct layout, long integers, single floats)."""
    lib = _lib()
    if lib is None or _ext is None:
        return "the osqp extension module or its C symbols are not available"
    if getattr(_ext, "OSQP_USE_LONG", 1) or getattr(_ext, "OSQP_USE_FLOAT", 1):
        return "this osqp build uses long integers or single floats"
    ours = _Settings()
    lib.osqp_set_default_settings(ctypes.byref(ours))
    theirs = _ext.OSQPSettings()
    _ext.osqp_set_default_settings(theirs)
    for field in _Settings._fields_:
        name = field[0]
        if name in ("linsys_solver", "cg_precond") or not hasattr(theirs, name):
            continue
        if float(getattr(ours, name)) != float(getattr(theirs, name)):
            got, want = getattr(ours, name), getattr(theirs, name)
            return f"OSQPSettings.{name} reads {got} (expected {want})"
    return None


def available() -> bool:
    """True when :class:`CSolver` can be used (see :func:`layout_problem`)."""
    return layout_problem() is None


class _Info2(NamedTuple):
    status_val: int
    iter: int
    prim_res: float


class _Sol2(NamedTuple):
    x: Array
    y: Array


class _Rho(NamedTuple):
    rho: float


def _csc(m: sp.csc_matrix) -> tuple[_Csc, tuple[Any, ...]]:
    ip = np.ascontiguousarray(m.indptr, dtype=np.int32)
    ii = np.ascontiguousarray(m.indices, dtype=np.int32)
    x = np.ascontiguousarray(m.data, dtype=np.float64)
    c = _Csc(
        m.shape[0],
        m.shape[1],
        ip.ctypes.data_as(ctypes.POINTER(_I)),
        ii.ctypes.data_as(ctypes.POINTER(_I)),
        x.ctypes.data_as(_P_F),
        x.size,
        -1,
        0,
    )
    return c, (ip, ii, x)


def _ptr(a: Array | None) -> Any:
    return None if a is None else a.ctypes.data_as(_P_F)


def _vector(a: Any, size: int, what: str) -> Array:
    """``a`` as a contiguous float64 vector of ``size`` values (else :class:`CApiError`)."""
    v = np.ascontiguousarray(a, dtype=np.float64)
    if v.shape != (size,):
        raise CApiError(f"OSQP {what}: expected {size} values, got shape {v.shape}")
    return v


def _check(rc: int, what: str) -> None:
    if rc != 0:
        raise CApiError(f"OSQP {what} failed with error code {rc}")


def _view(
    owner: Any, addr: int, offset: int, dtype: Any, count: int, stride: int = 0
) -> NDArray[Any]:
    """A numpy view of ``count`` values of ``dtype`` at ``addr + offset``, ``stride`` bytes
    apart (0: contiguous): OSQP's own memory, valid while its solver (``owner``, which the
    view keeps alive) lives."""
    itemsize = np.dtype(dtype).itemsize
    step = stride or itemsize
    buf = (ctypes.c_uint8 * (offset + (count - 1) * step + itemsize)).from_address(addr)
    buf.owner = owner  # (the view keeps the solver alive)
    return np.ndarray((count,), dtype=dtype, buffer=buf, offset=offset, strides=(step,))


class _Lifetime:
    """A token whose collection frees one OSQP solver (``osqp_cleanup``)."""


class CSolver:
    """One OSQP solver set up through the C API (``P`` upper triangular CSC, vectors
    float64; ``settings``: keyword arguments as for ``osqp.OSQP.setup``). Freed with
    ``osqp_cleanup`` when collected."""

    def __init__(
        self,
        p: sp.csc_matrix,
        q: Array,
        a: sp.csc_matrix,
        lo: Array,
        hi: Array,
        settings: dict[str, Any],
    ) -> None:
        lib = _lib()
        problem = layout_problem()
        if lib is None or problem is not None:
            raise CApiError(f"OSQP's C API is not usable here: {problem}")
        self._lib = lib
        st = _Settings()
        lib.osqp_set_default_settings(ctypes.byref(st))
        st.verbose = 0
        names = {f[0] for f in _Settings._fields_}
        for k, v in settings.items():
            if k not in names:
                raise CApiError(f"unknown OSQP setting {k!r}")
            try:
                setattr(st, k, type(getattr(st, k))(v))
            except (TypeError, ValueError) as exc:
                raise CApiError(f"OSQP setting {k!r}: {v!r} is not a number") from exc
        n, m = p.shape[0], a.shape[0]
        if p.shape != (n, n) or a.shape[1] != n:
            raise CApiError(f"OSQP setup: P is {p.shape} and A {a.shape}: need (n, n), (m, n)")
        p = sp.triu(p, format="csc")  # (OSQP takes P's upper triangle, CSC)
        a = sp.csc_matrix(a)
        p.sort_indices()
        a.sort_indices()
        self.nnz_p, self.nnz_a = p.nnz, a.nnz
        pc, keep_p = _csc(p)
        ac, keep_a = _csc(a)
        vecs = [_vector(v, size, "setup") for v, size in ((q, n), (lo, m), (hi, m))]
        solver = ctypes.POINTER(_Solver)()
        rc = lib.osqp_setup(
            ctypes.byref(solver), ctypes.byref(pc), _ptr(vecs[0]), ctypes.byref(ac),
            _ptr(vecs[1]), _ptr(vecs[2]), m, n, ctypes.byref(st),
        )  # fmt: skip
        del keep_p, keep_a
        _check(int(rc), "setup")
        self._st, self._names = st, names  # (kept for update_settings)
        self.address = int(ctypes.cast(solver, ctypes.c_void_p).value or 0)
        self.n, self.m = n, m
        # OSQP's memory lives as long as the solver and every view of it (no cycle: the views
        # hold the lifetime token, not the solver)
        self._life = _Lifetime()
        self._finalizer = weakref.finalize(self._life, lib.osqp_cleanup, self.address)
        s = solver.contents
        info = ctypes.addressof(s.info.contents)
        sv, it, pr = _Info.status_val.offset, _Info.iter.offset, _Info.prim_res.offset
        sol = s.solution.contents
        x_addr = ctypes.cast(sol.x, ctypes.c_void_p).value or 0
        y_addr = ctypes.cast(sol.y, ctypes.c_void_p).value or 0
        self.handle = SolverHandle(
            self.address,
            _view(self._life, info, sv, np.int32, 2, it - sv),
            _view(self._life, info, pr, np.float64, 1),
            _view(self._life, x_addr, 0, np.float64, n),
            _view(self._life, y_addr, 0, np.float64, m),
            _view(
                self._life,
                ctypes.addressof(s.settings.contents),
                _Settings.rho.offset,
                np.float64,
                1,
            ),
            float(st.rho),
        )
        #: OSQP's own timers of the last calls (s): setup, solve, update, polish, run
        self.times = _view(self._life, info, _Info.setup_time.offset, np.float64, 5)

    # ---- the extension object's methods (the generic path of ShootingQp) ---------------------
    def update_data_vec(
        self,
        q: Array | None = None,
        l: Array | None = None,  # noqa: E741 (the extension's keyword)
        u: Array | None = None,
    ) -> None:
        """``osqp_update_data_vec`` (None: leave that vector)."""
        what = "update_data_vec"
        qv = None if q is None else _vector(q, self.n, what)
        lv = None if l is None else _vector(l, self.m, what)
        uv = None if u is None else _vector(u, self.m, what)
        rc = self._lib.osqp_update_data_vec(self.address, _ptr(qv), _ptr(lv), _ptr(uv))
        _check(int(rc), what)

    def update_data_mat(self, P_x: Array | None, P_i: None, A_x: Array | None, A_i: None) -> None:
        """``osqp_update_data_mat`` with every entry's new value (no index lists)."""
        what = "update_data_mat"
        px = None if P_x is None else _vector(P_x, self.nnz_p, what)
        ax = None if A_x is None else _vector(A_x, self.nnz_a, what)
        np_ = 0 if px is None else px.size
        na = 0 if ax is None else ax.size
        rc = self._lib.osqp_update_data_mat(self.address, _ptr(px), None, np_, _ptr(ax), None, na)
        _check(int(rc), "update_data_mat")

    def warm_start(self, x: Array, y: Array) -> None:
        """``osqp_warm_start`` with primal ``x`` and dual ``y`` (scaled problem)."""
        xs = _vector(x, self.n, "warm_start")
        ys = _vector(y, self.m, "warm_start")
        _check(int(self._lib.osqp_warm_start(self.address, _ptr(xs), _ptr(ys))), "warm_start")

    def solve(self) -> None:
        """``osqp_solve`` (the outcome is in :attr:`info` and :attr:`solution`)."""
        self._lib.osqp_solve(self.address)

    def update_settings(self, **settings: Any) -> None:
        """``osqp_update_settings`` with these fields changed (those OSQP allows after its
        set-up, e.g. ``max_iter``, the tolerances, ``time_limit``; rho: :meth:`update_rho`)."""
        for k, v in settings.items():
            if k not in self._names:
                raise CApiError(f"unknown OSQP setting {k!r}")
            setattr(self._st, k, type(getattr(self._st, k))(v))
        rc = self._lib.osqp_update_settings(self.address, ctypes.byref(self._st))
        _check(int(rc), "update_settings")

    def update_rho(self, rho: float) -> None:
        """``osqp_update_rho`` (refactorizes)."""
        _check(int(self._lib.osqp_update_rho(self.address, float(rho))), "update_rho")

    def get_settings(self) -> _Rho:
        """The current rho (the only setting the generic path reads)."""
        return _Rho(float(self.handle.rho[0]))

    @property
    def info(self) -> _Info2:
        """Status, iterations and primal residual of the last solve."""
        h = self.handle
        return _Info2(int(h.info_i[0]), int(h.info_i[1]), float(h.info_f[0]))

    @property
    def solution(self) -> _Sol2:
        """Copies of the last solve's primal and dual solution."""
        return _Sol2(self.handle.x.copy(), self.handle.y.copy())


def load_for_kernels() -> bool:
    """Make the C API's library visible to numba's linker (so compiled kernels can call its
    functions by name, from numba's cache too). True when that worked and the layout fits."""
    path = library_path()
    if path is None or not available():
        return False
    try:
        from llvmlite import binding
    except ImportError:  # pragma: no cover - llvmlite comes with numba
        return False
    binding.load_library_permanently(path)
    return True

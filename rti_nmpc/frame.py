"""The kernel frame: every array and constant the compiled RTI phases read, as two flat
tables, so that a phase is one compiled call of a few arguments.

Numba unboxes each array argument of a call (about 0.1-0.2 us apiece: the packs of
:mod:`rti_nmpc.packs` hold some 60 arrays, 5 us a step at N = 7). A :class:`KernelFrame`
writes, once, each pack's fields in their NamedTuple order into

* ``ints`` (int64): per array its address and shape ``[addr, d0, d1, d2]`` (a 1-D array:
  ``[addr, n, stride_bytes, 0]``; only int32 ones may be strided: OSQP's info fields), per
  integer or bool field its value;
* ``floats`` (float64): per float field its value;

and the kernels (:func:`rti_nmpc.rti_kernels.prepare_frame` / ``feedback_frame``) rebuild the
packs as views of the same memory, in the same order (tests compare them with the packed
kernels). The arrays must stay where they are: every array of a pack is owned by the
controller or its QP and written only in place; the frame keeps a reference to each, and the
reference cache (the one pack that is rebuilt, when the reference is sampled again) is
written anew with :meth:`KernelFrame.replace`. Multi-dimensional arrays must be C-contiguous.
No numba here.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

#: ints per array slot
SLOT = 4


class FrameError(ValueError):
    """A pack cannot go into a frame (a non-contiguous array, an unsupported field)."""


def _add(value: Any, ints: list[int], floats: list[float], keep: list[Any], where: str) -> None:
    if isinstance(value, tuple):  # a nested pack
        for i, v in enumerate(value):
            _add(v, ints, floats, keep, f"{where}[{i}]")
    elif isinstance(value, np.ndarray):
        if value.dtype not in (np.float64, np.int64, np.int32):
            raise FrameError(f"{where}: a {value.dtype} array (float64, int64 or int32 only)")
        if value.ndim == 1 and value.dtype != np.int32 and value.strides[0] != value.itemsize:
            raise FrameError(f"{where}: a 1-D {value.dtype} array must be contiguous")
        if value.ndim == 1:
            ints += [int(value.ctypes.data), value.shape[0], int(value.strides[0]), 0]
        elif value.ndim in (2, 3) and value.flags.c_contiguous:
            shape = [*value.shape, 0][:3]
            ints += [int(value.ctypes.data), *map(int, shape)]
        else:
            raise FrameError(f"{where}: a {value.ndim}-D array must be C-contiguous (1-3 D)")
        keep.append(value)
    elif isinstance(value, bool | int | np.integer):
        ints.append(int(value))
    elif isinstance(value, float | np.floating):
        floats.append(float(value))
    else:
        raise FrameError(f"{where}: {type(value).__name__} cannot go into a kernel frame")


class KernelFrame:
    """The flat tables of ``packs`` (NamedTuples of :mod:`rti_nmpc.packs`, in the order the
    kernels unpack them)."""

    def __init__(self, packs: tuple[tuple[Any, ...], ...]) -> None:
        ints: list[int] = []
        floats: list[float] = []
        self._keep: list[list[Any]] = []
        self._starts: list[tuple[int, int]] = []
        for i, pack in enumerate(packs):
            self._starts.append((len(ints), len(floats)))
            keep: list[Any] = []
            _add(pack, ints, floats, keep, f"pack {i}")
            self._keep.append(keep)
        self.ints: NDArray[np.int64] = np.array(ints, dtype=np.int64)
        self.floats: NDArray[np.float64] = np.array(floats + [0.0], dtype=np.float64)

    def replace(self, index: int, pack: tuple[Any, ...]) -> None:
        """Write pack ``index`` anew (same field types and sizes in the tables)."""
        ints: list[int] = []
        floats: list[float] = []
        keep: list[Any] = []
        _add(pack, ints, floats, keep, f"pack {index}")
        i0, f0 = self._starts[index]
        end = self._starts[index + 1] if index + 1 < len(self._starts) else None
        n_i = (end[0] if end else self.ints.size) - i0
        n_f = (end[1] if end else self.floats.size - 1) - f0
        if len(ints) != n_i or len(floats) != n_f:
            raise FrameError(f"pack {index} changed its layout")
        self.ints[i0 : i0 + n_i] = ints
        self.floats[f0 : f0 + n_f] = floats
        self._keep[index] = keep

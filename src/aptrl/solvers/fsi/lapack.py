"""LAPACK's LU factorisation and solve, callable from compiled (numba) code.

The coupling's defect correction (:mod:`.ib`) factorises and solves one small dense system
(82 x 82 for the fin ray) several times per time step. Called from Python through
``scipy.linalg.lapack``, each call costs a few microseconds of wrapper work, as much as the
solve itself; called from compiled code, the loop that uses the solve (:func:`.ib._corrections`)
runs without returning to Python. Both routes call the same routines of the LAPACK that
scipy ships (``scipy.linalg.cython_lapack``, found with numba's
``get_cython_function_address``), so the results are the same to the last bit.

Pivots follow LAPACK's convention (1-based ``int32``), not ``scipy.linalg.lapack.dgetrf``'s
0-based one: use them only with :func:`getrs`.
"""

from __future__ import annotations

import llvmlite.binding
import numba
import numpy as np
from numba import types
from numba.extending import get_cython_function_address

# The routines are declared as external symbols, resolved when compiled code is linked, not
# as ctypes function objects (whose addresses numba would embed, so that no function calling
# them could be cached): the symbols are registered on import, before any cached kernel loads.
for _name in ("dgetrf", "dgetrs"):
    llvmlite.binding.add_symbol(f"aptrl_{_name}", get_cython_function_address("scipy.linalg.cython_lapack", _name))
_p = types.voidptr
# void dgetrf(int *m, int *n, double *a, int *lda, int *ipiv, int *info)
_dgetrf = types.ExternalFunction("aptrl_dgetrf", types.void(_p, _p, _p, _p, _p, _p))
# void dgetrs(char *trans, int *n, int *nrhs, double *a, int *lda, int *ipiv, double *b, int *ldb, int *info)
_dgetrs = types.ExternalFunction("aptrl_dgetrs", types.void(_p, _p, _p, _p, _p, _p, _p, _p, _p))
_NO_TRANSPOSE = ord("N")


@numba.njit(cache=True)
def getrf(a):  # pragma: no cover
    """LU factors of the square column-major ``a`` in place (``a`` must be ``M.T`` of a C
    array, or Fortran-ordered): returns the 1-based pivots and LAPACK's ``info`` (< 0: an
    illegal argument; > 0: an exactly zero pivot, the factors are still complete)."""
    n = a.shape[0]
    ints = np.array([n, n, n, 0], dtype=np.int32)  # m, n, lda, info
    piv = np.empty(n, dtype=np.int32)
    _dgetrf(ints[0:].ctypes, ints[1:].ctypes, a.ctypes, ints[2:].ctypes, piv.ctypes, ints[3:].ctypes)
    return piv, ints[3]


@numba.njit(cache=True)
def getrs(lu, piv, b):  # pragma: no cover
    """``x`` with ``M x = b`` from :func:`getrf`'s factors ``lu`` (column-major) and pivots;
    returns ``x`` (a new array) and LAPACK's ``info`` (< 0: an illegal argument)."""
    n = lu.shape[0]
    x = b.copy()
    trans = np.array([_NO_TRANSPOSE], dtype=np.uint8)
    ints = np.array([n, 1, n, n, 0], dtype=np.int32)  # n, nrhs, lda, ldb, info
    _dgetrs(trans.ctypes, ints[0:].ctypes, ints[1:].ctypes, lu.ctypes, ints[2:].ctypes, piv.ctypes,
            x.ctypes, ints[3:].ctypes, ints[4:].ctypes)
    return x, ints[4]

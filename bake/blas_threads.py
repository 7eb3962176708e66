"""numpy's OpenBLAS held to one thread while a bake runs: ``one_thread()``.

OpenBLAS runs a large matrix product (above about 2.6e5 multiply-adds) on every
core, and its worker threads then spin for a while waiting for the next one. A
bake makes a few such products per object (world positions and normals, the
relit level, the relight, the error estimate's truncation) between its ray
chunks, so on a 2-core machine a spinning BLAS thread takes a core from the
bake's own threads (Embree and numpy, core.parallel). Measured on the bunny-like
scene of benchmarks/bench_vs_cycles.py (2 threads, load about 2): 5.0-5.4 s of
CPU with one BLAS thread against 6.0-7.0 s without, the results bit-identical
(OpenBLAS splits a product's rows or columns between its threads).

Only numpy's own OpenBLAS (the library its wheels ship, ``numpy.libs`` or
``numpy/.dylibs``) is touched, and the thread count it had is put back after;
where none is found (Accelerate, MKL, a numpy built otherwise) nothing changes.
"""
import contextlib
import ctypes
import glob
import os

#: (get, set) symbol pairs of the OpenBLAS builds numpy's wheels ship.
_SYMBOLS = (("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
            ("openblas_get_num_threads64_", "openblas_set_num_threads64_"),
            ("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"),
            ("openblas_get_num_threads", "openblas_set_num_threads"))
_found = None


def _controls():
    """[(get, set)] ctypes functions of numpy's OpenBLAS libraries (found once)."""
    global _found
    if _found is None:
        _found = []
        try:
            import numpy
            here = os.path.dirname(numpy.__file__)
            paths = (glob.glob(os.path.join(os.path.dirname(here), "numpy.libs", "*openblas*"))
                     + glob.glob(os.path.join(here, ".dylibs", "*openblas*")))
            for path in paths:
                lib = ctypes.CDLL(path)
                for get, set_ in _SYMBOLS:
                    if hasattr(lib, get) and hasattr(lib, set_):
                        _found.append((getattr(lib, get), getattr(lib, set_)))
                        break
        except (ImportError, OSError):
            _found = []
    return _found


@contextlib.contextmanager
def one_thread():
    """numpy's OpenBLAS on one thread inside the block, as it was after it."""
    saved = []
    for get, set_ in _controls():
        try:
            saved.append((set_, int(get())))
            set_(1)
        except (OSError, ValueError):
            pass
    try:
        yield
    finally:
        for set_, threads in saved:
            set_(threads)

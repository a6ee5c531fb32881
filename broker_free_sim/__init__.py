"""formation-mpc core: scenario, model, cost, metrics, messages and their codec, the fault model, the plant. No processes, transports, terminals or viewers."""

import os

# One BLAS thread per process (unless the user chose): a run is several processes on few
# cores, and OpenBLAS's idle threads spin; the BLAS work here (L-BFGS-B on 54 variables)
# is far too small to share. Set before numpy loads OpenBLAS.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _kernel_cache_dir() -> str:
    """numba's on-disk cache (cache=True) checks only the stamp of a kernel's own file, not
    of the kernels it calls from other files: after an update, a stale cache can run old
    machine code on new array layouts (a segfault, seen here). So the cache lives in a
    folder of its own per version of the kernels' sources (this package and agents/):
    any change compiles afresh, once."""
    import hashlib
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    digest = hashlib.sha1()
    for path in sorted([*root.glob("broker_free_sim/*.py"), *root.glob("agents/*.py")]):
        digest.update(path.name.encode() + path.read_bytes())
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return str(cache / "formation-mpc" / "numba" / digest.hexdigest()[:16])


os.environ.setdefault("NUMBA_CACHE_DIR", _kernel_cache_dir())  # before numba loads (agents/ imports this first)

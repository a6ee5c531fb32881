"""formation-mpc core: scenario, model, cost, metrics, messages and their codec, the fault model, the plant. No processes, transports, terminals or viewers."""

import os

# The version of the numerics: which random draws and which arithmetic decide a run
# (broker_free_sim/streams.py; docs/numerics.md). summary.json says which made its figures.
NUMERICS = 2

# One BLAS thread per process (unless the user chose): a run is several processes on few
# cores, and OpenBLAS's idle threads spin; the BLAS work here (L-BFGS-B on 54 variables)
# is far too small to share. Set before numpy loads OpenBLAS.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# The compiled kernels' threads (numba's OpenMP layer) spin at a barrier before they sleep.
# Where processes share the cores with more threads than there are cores, a spinning thread
# holds the core its partner needs: two in-process runs of two threads each on two cores
# took 8.4 s where each alone took 0.12 s, at GNU OpenMP's default; 0.6 s at 3,000 spins,
# and one run alone is as fast at 3,000 as at the default (measured on a 2-core machine).
# Read when OpenMP loads, at the first parallel kernel.
os.environ.setdefault("GOMP_SPINCOUNT", "3000")


from pathlib import Path  # noqa: E402

from broker_free_sim import kernel_cache  # noqa: E402

kernel_cache.use_for(Path(__file__).parent)  # before any kernel of the core loads numba

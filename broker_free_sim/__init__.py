"""formation-mpc core: scenario, model, cost, metrics, messages and their codec, the fault model, the plant. No processes, transports, terminals or viewers."""

import os

# One BLAS thread per process (unless the user chose): a run is several processes on few
# cores, and OpenBLAS's idle threads spin; the BLAS work here (L-BFGS-B on 54 variables)
# is far too small to share. Set before numpy loads OpenBLAS.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


from pathlib import Path  # noqa: E402

from broker_free_sim import kernel_cache  # noqa: E402

kernel_cache.use_for(Path(__file__).parent)  # before any kernel of the core loads numba

"""Optimisers and the robot agent."""

from pathlib import Path

from broker_free_sim import kernel_cache

# The controllers' kernels call the core's: numba's cache is keyed by both packages' sources.
kernel_cache.use_for(Path(kernel_cache.__file__).parent, Path(__file__).parent)

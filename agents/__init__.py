"""Optimisers and the robot agent."""

import broker_free_sim  # noqa: F401 -- sets numba's cache folder before any kernel here loads numba

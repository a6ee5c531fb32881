"""Numerical checks shared by the tests."""

import numpy as np


def central_difference(f, x: np.ndarray, h: float) -> np.ndarray:
    """The gradient of the scalar f at x by central differences of step h, one coordinate
    at a time (the reference an analytic gradient is checked against)."""
    grad = np.empty_like(x)
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h
        grad[i] = (f(x + e) - f(x - e)) / (2 * h)
    return grad

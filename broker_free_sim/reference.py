"""Reference paths X_r(t) = (x_r, y_r, theta_r), evaluated for whole arrays of times.

theta_r is atan2(dy_r/dt, dx_r/dt) from the analytic derivative (paper, section 3.4);
a fixed reference point has the heading it is given.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Each kind's parameters and their defaults; a value's type is the default's
# (float, or a tuple of two floats for a point, or a list of points).
KINDS: dict[str, dict[str, object]] = {
    "sinusoid": {"speed": 0.1, "amplitude": 0.8, "angular_frequency": 0.1, "origin": (0.0, 0.0)},
    "circle": {"center": (0.0, 0.0), "radius": 1.0, "angular_speed": 0.1, "phase": 0.0},
    "line": {"start": (0.0, 0.0), "heading": 0.0, "speed": 0.1},
    "lemniscate": {"center": (0.0, 0.0), "scale": 1.0, "angular_speed": 0.05},
    "waypoints": {"points": [], "speed": 0.1},
    "fixed": {"point": (0.0, 0.0), "heading": 0.0},
}


@dataclass(frozen=True)
class Reference:
    kind: str
    params: dict = field(default_factory=dict)

    def poses(self, t) -> np.ndarray:
        """Reference poses at times t (any shape); returns shape t.shape + (3,)."""
        t = np.asarray(t, dtype=float)
        x, y, dx, dy = _PATHS[self.kind](self.params, t)
        return np.stack([x, y, np.arctan2(dy, dx)], axis=-1)


def _sinusoid(p, t):
    ox, oy = p["origin"]
    a, w, s = p["amplitude"], p["angular_frequency"], p["speed"]
    return ox + s * t, oy + a * np.sin(w * t), np.full_like(t, s), a * w * np.cos(w * t)


def _circle(p, t):
    cx, cy = p["center"]
    r, w = p["radius"], p["angular_speed"]
    a = p["phase"] + w * t
    return cx + r * np.cos(a), cy + r * np.sin(a), -r * w * np.sin(a), r * w * np.cos(a)


def _line(p, t):
    sx, sy = p["start"]
    c, s = np.cos(p["heading"]), np.sin(p["heading"])
    v = p["speed"]
    return sx + v * c * t, sy + v * s * t, np.full_like(t, v * c), np.full_like(t, v * s)


def _lemniscate(p, t):
    """Lemniscate of Gerono: x = a sin(s), y = a sin(s) cos(s), s = w t."""
    cx, cy = p["center"]
    a, w = p["scale"], p["angular_speed"]
    s = w * t
    return (cx + a * np.sin(s), cy + 0.5 * a * np.sin(2 * s),
            a * w * np.cos(s), a * w * np.cos(2 * s))


def _waypoints(p, t):
    """Piecewise-linear path at constant speed; holds the last point at the end."""
    pts = np.asarray(p["points"], dtype=float)
    seg = np.diff(pts, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    starts = np.concatenate([[0.0], np.cumsum(length)])
    s = np.clip(p["speed"] * t, 0.0, starts[-1])
    i = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(seg) - 1)
    u = seg[i] / length[i, None]
    pos = pts[i] + u * (s - starts[i])[..., None]
    return pos[..., 0], pos[..., 1], u[..., 0], u[..., 1]


def _fixed(p, t):
    """A point that does not move; its "velocity" is the unit vector of its heading, which
    only the heading is taken from."""
    x, y = p["point"]
    h = p["heading"]
    return np.full_like(t, x), np.full_like(t, y), np.full_like(t, np.cos(h)), np.full_like(t, np.sin(h))


_PATHS = {"sinusoid": _sinusoid, "circle": _circle, "line": _line,
          "lemniscate": _lemniscate, "waypoints": _waypoints, "fixed": _fixed}

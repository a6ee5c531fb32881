"""Formation patterns (world-frame offsets p_j, centred on the origin) and neighbour graphs."""

from __future__ import annotations

import math

import numpy as np

PATTERNS = ("line", "triangle", "wedge", "polygon", "grid")
GRAPHS = ("complete", "ring", "chain", "star", "nearest")


def pattern_offsets(pattern: str, count: int, spacing: float) -> np.ndarray:
    """Offsets (count, 2) of a named pattern with neighbouring slots `spacing` apart.

    Every pattern is centred (sum of offsets is zero, section 3.1). For three robots
    "triangle" and "polygon" give the paper's Fig. 1 offsets.
    """
    if pattern == "line":  # abreast, across the direction of travel (+x)
        pts = [(0.0, -i * spacing) for i in range(count)]
    elif pattern == "polygon":  # regular polygon of side `spacing`, first vertex on top, clockwise
        if count == 1:
            pts = [(0.0, 0.0)]
        else:
            radius = spacing / (2.0 * math.sin(math.pi / count))
            pts = [(radius * math.cos(math.pi / 2 - 2 * math.pi * i / count),
                    radius * math.sin(math.pi / 2 - 2 * math.pi * i / count)) for i in range(count)]
    elif pattern == "triangle":  # rows of 1, 2, 3, ... robots, apex on top, each row from +x to -x
        pts, row = [], 0
        while len(pts) < count:
            for c in range(row + 1):
                if len(pts) < count:
                    pts.append(((row / 2 - c) * spacing, -row * spacing * math.sqrt(3) / 2))
            row += 1
    elif pattern == "wedge":  # leader in front (+x), the others behind on alternating sides
        pts = [(0.0, 0.0)]
        for i in range(1, count):
            rank = (i + 1) // 2
            side = 1.0 if i % 2 else -1.0
            pts.append((-rank * spacing * math.sqrt(3) / 2, side * rank * spacing / 2))
    elif pattern == "grid":
        cols = math.ceil(math.sqrt(count))
        pts = [((i % cols) * spacing, -(i // cols) * spacing) for i in range(count)]
    else:
        raise ValueError(f"unknown formation pattern {pattern!r}")
    offsets = np.asarray(pts, dtype=float).reshape(count, 2)
    return offsets - offsets.mean(axis=0)


def graph_neighbours(kind: str, count: int, edges=None, offsets=None, k: int = 4) -> tuple[tuple[int, ...], ...]:
    """Neighbour sets N_j of an undirected graph: a named kind, or an explicit edge list.
    "nearest": each robot and the k robots whose formation slots (`offsets`) are nearest
    its own (ties by index), the edges taken both ways, so a robot may have more than k."""
    if kind == "complete":
        pairs = [(i, j) for i in range(count) for j in range(i + 1, count)]
    elif kind == "ring":
        pairs = [(i, (i + 1) % count) for i in range(count)] if count > 2 else _chain(count)
    elif kind == "chain":
        pairs = _chain(count)
    elif kind == "star":
        pairs = [(0, j) for j in range(1, count)]
    elif kind == "nearest":
        pairs = _nearest(np.asarray(offsets, float), k)
    elif kind == "explicit":
        pairs = [tuple(e) for e in edges]
    else:
        raise ValueError(f"unknown graph kind {kind!r}")
    nbrs: list[set[int]] = [set() for _ in range(count)]
    for i, j in pairs:
        if i != j:
            nbrs[i].add(j)
            nbrs[j].add(i)
    return tuple(tuple(sorted(n)) for n in nbrs)


def _nearest(offsets: np.ndarray, k: int):
    distance = np.linalg.norm(offsets[:, None, :] - offsets[None, :, :], axis=2)
    np.fill_diagonal(distance, np.inf)
    nearest = np.argsort(distance, axis=1, kind="stable")[:, :min(k, len(offsets) - 1)]
    return [(i, int(j)) for i, row in enumerate(nearest) for j in row]


def _chain(count: int):
    return [(i, i + 1) for i in range(count - 1)]


def graph_edges(neighbours) -> list[tuple[int, int]]:
    """Undirected edges (i < j) of a neighbour structure, in a stable order."""
    return [(i, j) for i, nb in enumerate(neighbours) for j in nb if i < j]

"""Where measurements fall along a path: every ``spacing`` of travelled length.

A residual r (length travelled since the last measurement) carries across edges. On an
edge of length d the first measurement lies ``spacing - r`` from the edge start and further
ones every ``spacing``, each only while the length still ahead is *strictly* greater than the
next spacing. Afterwards r is the length from the last measurement to the edge end, or
r + d if the edge had none. Net effect: one measurement per ``spacing`` of path, none at the
start position. This is the CAtNIPP reference rule; planners use it to score routes too,
and the fruit3d task uses it for its 3-D segments (points of any dimension).
"""

from __future__ import annotations

import numpy as np


def place_measurements(start: np.ndarray, end: np.ndarray, residual: float,
                       spacing: float = 0.2) -> tuple[np.ndarray, float]:
    """Measurement points on the straight edge start -> end and the residual after it.

    Returns:
        (points, residual): (M, d) points in travel order and the new residual.
    """
    start = np.asarray(start, dtype=np.float64)
    end = np.asarray(end, dtype=np.float64)
    delta = end - start
    # np.hypot for 2-D keeps the light task's datasets bit-identical to earlier releases.
    length = float(np.hypot(*delta)) if delta.size == 2 else float(np.sqrt((delta * delta).sum()))
    offsets = []
    ahead = length
    next_gap = spacing - residual
    travelled = 0.0
    while ahead > next_gap:
        travelled += next_gap
        offsets.append(travelled)
        ahead -= next_gap
        next_gap = spacing
    if not offsets:
        return np.empty((0, start.size)), residual + length
    fractions = np.asarray(offsets) / length
    points = start[None, :] + fractions[:, None] * (end - start)[None, :]
    return points, ahead


def path_measurements(coords: np.ndarray, residual: float, spacing: float = 0.2) -> tuple[np.ndarray, float]:
    """Measurement points along a polyline through (P, d) ``coords``, residual carried."""
    chunks = []
    for a, b in zip(coords[:-1], coords[1:]):
        points, residual = place_measurements(a, b, residual, spacing)
        chunks.append(points)
    if not chunks:
        return np.empty((0, np.shape(coords)[-1])), residual
    return np.concatenate(chunks), residual

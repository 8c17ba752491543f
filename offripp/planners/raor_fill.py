"""RAOr's route fill (cheapest insertion in a biased random order), compiled when numba is
installed.

:func:`fill_numpy` is the reference: the vectorised numpy form of the fill that
:mod:`offripp.planners.raor` describes. :func:`fill_compiled` computes exactly the same
route and length, bit for bit: the same floating-point operations in the same order (each
insertion cost is ``metric[a, c] + metric[c, b] - metric[a, b]``, evaluated left to right,
no fast-math), the same first-minimum tie rule as ``numpy.argmin`` and the same filtering.
It only removes the interpreter's per-call cost of the numpy form's ~15 small array
operations per inserted waypoint, which dominated RAOr's planning time
(``offripp bench raor`` measures both side by side).

numba is optional (a robot with ``pip install --no-deps offripp`` has the numpy form): when it
is missing, :data:`COMPILED` is False and :func:`fill` is the numpy form.
"""

from __future__ import annotations

import numpy as np

try:  # optional: the compiled fill needs numba, the numpy fill does not
    import numba
except ImportError:  # pragma: no cover - exercised on installs without numba
    numba = None

ZERO_COST = 1e-9  # insertion cost treated as "already on the route"

COMPILED = numba is not None


def fill_numpy(metric: np.ndarray, metric_t: np.ndarray, route: list[int], cand: np.ndarray,
               total: float, budget: float) -> tuple[list[int], float]:
    """Insert the candidates ``cand`` (in draw order) by cheapest insertion while the route
    fits in ``budget``; the reference form. ``metric_t`` is ``metric.T`` (C-contiguous). The
    route's own legs must be finite (unreachable pairs elsewhere may be inf): then no
    insertion cost is NaN, which both forms rely on to agree."""
    w = np.asarray(route)
    heads, tails = w[:-1], w[1:]
    delta = (metric[heads[:, None], cand[None, :]] + metric_t[tails[:, None], cand[None, :]]
             - metric[heads, tails][:, None])  # (legs, candidates)
    pos = np.argmin(delta, axis=0)
    best = delta[pos, np.arange(len(cand))]
    keep = (best > ZERO_COST) & (total + best <= budget)
    cand, best, pos = cand[keep], best[keep], pos[keep]
    route = list(route)
    # Invariant: cand holds, in draw order, the candidates that fit now; best/pos are their
    # cheapest insertion cost and leg. The next draw that fits is therefore cand[0].
    while len(cand):
        u, p = int(cand[0]), int(pos[0])
        total += float(best[0])
        a, b = route[p], route[p + 1]
        route.insert(p + 1, u)
        cand, best, pos = cand[1:], best[1:], pos[1:]
        if not len(cand):
            break
        d1 = metric[a, cand] + metric_t[u, cand] - metric[a, u]
        d2 = metric[u, cand] + metric_t[b, cand] - metric[u, b]
        stale = pos == p  # their cheapest leg (a, b) is gone
        pos = pos + (pos > p)
        fresh = np.minimum(d1, d2)
        better = stale | (fresh < best)
        best = np.where(better, fresh, best)
        pos = np.where(better, np.where(d1 <= d2, p, p + 1), pos)
        if stale.any():
            idx = np.flatnonzero(stale)
            c = cand[idx]
            w = np.asarray(route)
            heads, tails = w[:-1], w[1:]
            dd = (metric[heads[:, None], c[None, :]] + metric_t[tails[:, None], c[None, :]]
                  - metric[heads, tails][:, None])
            bp = np.argmin(dd, axis=0)
            pos[idx] = bp
            best[idx] = dd[bp, np.arange(len(c))]
        keep = (best > ZERO_COST) & (total + best <= budget)
        if not keep.all():
            cand, best, pos = cand[keep], best[keep], pos[keep]
    return route, total


def _cheapest_leg(metric, metric_t, route, length, c):  # pragma: no cover - compiled
    """Candidate ``c``'s cheapest insertion (cost, leg) into ``route[:length]``: the first
    minimum, as numpy.argmin."""
    best = np.inf
    leg_of_best = 0
    for leg in range(length - 1):
        h = route[leg]
        t = route[leg + 1]
        d = metric[h, c] + metric_t[t, c] - metric[h, t]
        if leg == 0 or d < best:
            best = d
            leg_of_best = leg
    return best, leg_of_best


def _fill_kernel(metric, metric_t, route, cand, total, budget, zero_cost):  # pragma: no cover - compiled
    """The numpy form's loop, element by element (compiled by numba). ``route`` has room for
    every candidate; returns (route, its used length, total)."""
    length = 0
    while length < route.shape[0] and route[length] >= 0:
        length += 1
    count = cand.shape[0]
    best = np.empty(count)
    pos = np.empty(count, np.int64)
    alive = np.zeros(count, np.bool_)
    for j in range(count):
        best[j], pos[j] = _cheapest_leg(metric, metric_t, route, length, cand[j])
        alive[j] = best[j] > zero_cost and total + best[j] <= budget
    head = 0
    while True:
        while head < count and not alive[head]:
            head += 1
        if head >= count:
            break
        u = cand[head]
        p = pos[head]
        total += best[head]
        a = route[p]
        b = route[p + 1]
        for i in range(length, p + 1, -1):
            route[i] = route[i - 1]
        route[p + 1] = u
        length += 1
        alive[head] = False
        head += 1
        for j in range(head, count):
            if not alive[j]:
                continue
            c = cand[j]
            d1 = metric[a, c] + metric_t[u, c] - metric[a, u]
            d2 = metric[u, c] + metric_t[b, c] - metric[u, b]
            stale = pos[j] == p
            if pos[j] > p:
                pos[j] += 1
            fresh = min(d1, d2)
            if stale or fresh < best[j]:
                best[j] = fresh
                pos[j] = p if d1 <= d2 else p + 1
            if stale:  # the cheapest leg (a, b) is gone: look at every leg of the new route
                best[j], pos[j] = _cheapest_leg(metric, metric_t, route, length, c)
            alive[j] = best[j] > zero_cost and total + best[j] <= budget
    return route, length, total


if COMPILED:
    try:  # the compiled kernels cached on disk beside the module (or in numba's user cache folder)
        _cheapest_leg = numba.njit(cache=True, nogil=True)(_cheapest_leg)
        _compiled_kernel = numba.njit(cache=True, nogil=True)(_fill_kernel)
    except RuntimeError:  # no writable cache location (a read-only install run as a service user)
        _cheapest_leg = numba.njit(cache=False, nogil=True)(getattr(_cheapest_leg, "py_func", _cheapest_leg))
        _compiled_kernel = numba.njit(cache=False, nogil=True)(_fill_kernel)


def fill_compiled(metric: np.ndarray, metric_t: np.ndarray, route: list[int], cand: np.ndarray,
                  total: float, budget: float) -> tuple[list[int], float]:
    """:func:`fill_numpy`'s result, bit for bit, from the compiled loop (needs numba)."""
    if not COMPILED:
        raise RuntimeError("the compiled RAOr fill needs numba (pip install numba)")
    buffer = np.full(len(route) + len(cand), -1, dtype=np.int64)
    buffer[: len(route)] = route
    out, length, total = _compiled_kernel(metric, metric_t, buffer, np.ascontiguousarray(cand, dtype=np.int64),
                                          float(total), float(budget), ZERO_COST)
    return [int(v) for v in out[:length]], float(total)


fill = fill_compiled if COMPILED else fill_numpy

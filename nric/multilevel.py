"""A multilevel start in time for the NRIC path problem (issue 17, item 1): fewer full-size Newton steps.

The Euler-Lagrange equation of inner shape ``k`` of a time-discrete geodesic involves only ``W(z_k-1, z_k) +
W(z_k, z_k+1)``: it is the equation of the geodesic of two steps between ``z_k-1`` and ``z_k+1``, whose one inner
shape is the *geodesic midpoint* of its neighbours. So a path of ``K`` steps is refined from one of ``K / 2`` by
inserting, between consecutive coarse shapes, their midpoint: an independent problem of one inner shape each, small
and all of one pattern (one ordering and symbolic analysis serve every midpoint). The levels halve exactly
(``K -> K/2 -> ... -> K0``, down to ``K0 <= 4`` or an odd ``K0``): a discrete geodesic has steps of equal energy,
so a coarse shape ``j`` belongs at time ``j / Kc``, which is a fine node only when ``Kc`` divides ``K`` (nested but
uneven grids, e.g. 7 -> 4, would place the coarse shapes up to half a fine step off). The coarsest path is solved in
full, each finer one is only refined, and the full problem is then solved from the refined path (its shapes
integrable: the start multipliers are the least-squares ones). With no coarser level (``K <= 4`` or odd) the start
is the linear blend.
"""

from __future__ import annotations

import time

import numpy as np

__all__ = ["time_levels", "multilevel_start"]

COARSEST = 4  # the coarsest path solved in full has at most this many steps


def time_levels(n_steps: int, coarsest: int = COARSEST) -> list[int]:
    """``[K, K/2, ..., K0]``, halving while the count is even and above ``coarsest`` (``[K]``: no coarser
    level)."""
    levels = [int(n_steps)]
    while levels[-1] > coarsest and levels[-1] % 2 == 0:
        levels.append(levels[-1] // 2)
    return levels


def _serial(solve, tasks):
    return [solve(*t) for t in tasks]


def multilevel_start(solve, zA, zB, n_steps: int, coarsest: int = COARSEST, map_midpoints=_serial):
    """``(Z, lam, info)``: the start path ``(n_steps + 1, 2E)``, its multipliers (the full problem's layout:
    ``n_steps - 1`` blocks of one shape's constraints; None where a solve reported none) and a summary.

    ``solve(z_start, z_end, K)`` returns ``(Z, result)``: the NRIC path of ``K`` steps between two NRIC vectors
    (solved from the linear blend, the caller's energy, region and solver) and the solver's result. A coarse or
    midpoint solve that does not converge still gives its best iterate (the full solve decides; the summary counts
    them); a path that is not finite falls back to the linear blend between its ends.

    ``map_midpoints(solve, tasks)`` returns ``[solve(*t) for t in tasks]`` for the midpoints of one level (they
    are independent: the caller may run them in parallel, :func:`nric.parallel.map_forked`); the results only
    need the solver result's ``lam``, ``success`` and ``stats.n_iterations``."""
    t0 = time.perf_counter()
    levels = time_levels(n_steps, coarsest)
    if len(levels) == 1:
        t = (np.arange(n_steps + 1) / n_steps)[:, None]
        return (1 - t) * zA + t * zB, None, {"levels": levels, "seconds": time.perf_counter() - t0,
                                             "note": "no coarser level (K <= 4 or odd): linear blend"}
    K0 = levels[-1]
    Z, result = solve(zA, zB, K0)
    info = {"levels": levels, "coarse_iterations": int(result.stats.n_iterations), "midpoints": 0,
            "midpoint_iterations": 0, "unconverged": int(not result.success), "fallbacks": 0}
    Z = _finite_or_blend(Z, zA, zB, info)
    lam = _multipliers(result, K0 - 1)
    for Kf in reversed(levels[:-1]):  # loop over time levels, coarse to fine
        fine = np.empty((Kf + 1, Z.shape[1]))
        fine[0::2] = Z
        fine_lam = None if lam is None else np.empty((Kf - 1, lam.shape[1]))
        if fine_lam is not None:
            # A coarse shape's equation is K (d2 W(prev, z) + d1 W(z, next)), a second difference of the path
            # to leading order: its neighbours half as far away divide it by 4, twice the factor K multiplies it
            # by 2, so its multipliers halve (measured on the plate: 1.95-1.99 between the two).
            fine_lam[1::2] = lam / 2
        solved = map_midpoints(solve, [(Z[j], Z[j + 1], 2) for j in range(len(Z) - 1)])
        for j, (mid, r) in enumerate(solved):  # loop over coarse segments (path steps)
            mid = _finite_or_blend(mid, Z[j], Z[j + 1], info)
            fine[2 * j + 1] = mid[1]
            mid_lam = _multipliers(r, 1)
            if fine_lam is not None and mid_lam is not None and mid_lam.shape[1] == fine_lam.shape[1]:
                # Exact for a midpoint: the fine equation of shape 2j+1 is the two-step problem's, scaled by K / 2.
                fine_lam[2 * j] = Kf / 2 * mid_lam[0]
            else:
                fine_lam = None
            info["midpoints"] += 1
            info["midpoint_iterations"] += int(r.stats.n_iterations)
            info["unconverged"] += int(not r.success)
        Z, lam = fine, fine_lam
    info["seconds"] = time.perf_counter() - t0
    info["multipliers"] = lam is not None
    return Z, (None if lam is None else lam.reshape(-1)), info


def _multipliers(result, n_inner):
    """The solver's multipliers as ``(n_inner, m_shape)``, or None (no constraints, none reported)."""
    lam = getattr(result, "lam", None)
    if lam is None or len(lam) == 0 or len(lam) % n_inner or not np.all(np.isfinite(lam)):
        return None
    return np.asarray(lam, np.float64).reshape(n_inner, -1)


def _finite_or_blend(Z, za, zb, info):
    if np.all(np.isfinite(Z)):
        return Z
    info["fallbacks"] += 1
    t = (np.arange(len(Z)) / (len(Z) - 1))[:, None]
    return (1 - t) * za + t * zb

"""Many frames from a solved path: resampling a discrete geodesic for playback and export.

A path of ``n_steps = K`` segments holds ``K + 1`` shapes at times ``t_k = k / K``; ``resample(path, n_frames)``
gives ``n_frames`` shapes at ``t_j = j / (n_frames - 1)``. A frame whose time is a node's (``j K`` divisible by
``n_frames - 1``, found in integers, so no rounding decides it) *is* that node, bit for bit: ``n_frames = K + 1``
returns the path itself. The others come from one of two modes:

``"exact"``
    geodesic subdivision: the frames inside segment ``s`` are shapes of the discrete geodesic between its two
    nodes in ``M`` steps, ``M`` the smallest number of steps that puts every such frame on a node
    (``M = (n_frames - 1) / gcd(n_frames - 1, K)`` or less: 2 when ``n_frames - 1 = 2 K``, a midpoint). Every
    segment is one :meth:`ShapeSpace.interpolate` of one pattern, so the set-up is made once. Cost: ``K``
    geodesics of ``M`` steps; choose ``n_frames - 1`` a multiple of ``K`` to keep ``M`` small.
``"spline"``
    the cheap way: a cubic spline in NRIC through the nodes (``scipy.interpolate.CubicSpline`` on ``z`` over the
    node times, not-a-knot ends; dihedrals unwrapped along the path), each frame reconstructed by least squares
    (:func:`nric.reconstruct`, ``method="least_squares"``, started from the previous frame). The spline's NRIC
    is not integrable between the nodes; the reconstruction finds the mesh that fits it best.

Both modes place a frame inside segment ``s`` at local time ``r`` rigidly onto the position blend
``(1 - r) V_s + r V_{s+1}`` (as :func:`nric.geodesic.place_frames` places inner shapes), so the frames play
smoothly. With ``error=True`` the spline is measured against the exact frames: the largest vertex deviation
after rigid alignment, relative to the bounding-box diagonal of the path's first shape, and the path energy
excess of the frames, ``(n_frames - 1) sum W`` over consecutive frames, spline minus exact.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch

from .errors import ConvergenceWarning, NRICError

__all__ = ["MODES", "ResampleResult", "resample"]

MODES = ("exact", "spline")


@dataclass
class ResampleResult:
    """``n_frames`` shapes along a path.

    Attributes
    ----------
    vertices : (n_frames, n_vertices, 3) float64 array
    z : (n_frames, 2 * n_edges) float64 array
        The nodes' NRIC as in the path; the exact frames' as solved; the spline frames' from their meshes.
    times : (n_frames,) float64 array
        ``j / (n_frames - 1)``.
    nodes : (n_frames,) int array
        The path node a frame is (``-1`` for frames between nodes).
    path_energy : float
        ``(n_frames - 1) sum_j W[z_j, z_{j+1}]`` of the frames' meshes.
    error : dict or None
        With ``error=True``: the spline against the exact frames (``max_vertex_deviation`` and
        ``vertex_deviation`` per frame, relative to the bounding-box diagonal; ``path_energy_exact``,
        ``path_energy_spline``, ``energy_excess``, ``relative_energy_excess``; ``max_integrability_violation`` of
        the spline's NRIC).
    """

    vertices: np.ndarray
    z: np.ndarray
    times: np.ndarray
    nodes: np.ndarray
    mode: str
    n_steps: int
    path_energy: float
    success: bool
    message: str
    wall_time_s: dict
    error: dict | None = None
    settings: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(self.vertices)

    def report(self) -> dict:
        """Plain-JSON summary (non-finite values as ``null``)."""
        from .geodesic import _finite_or_null

        return _finite_or_null({
            "operation": "resample", "mode": self.mode, "n_steps": int(self.n_steps), "n_frames": self.n_frames,
            "times": [float(t) for t in self.times], "nodes": [int(n) for n in self.nodes],
            "path_energy": float(self.path_energy), "success": bool(self.success), "message": self.message,
            "wall_time_s": {k: float(v) for k, v in self.wall_time_s.items()}, "error": self.error,
            "settings": self.settings,
        })


def _check(n_frames, mode):
    if isinstance(n_frames, bool) or not isinstance(n_frames, (int, np.integer)) or n_frames < 2:
        raise NRICError(f"n_frames must be an integer >= 2, got {n_frames!r}")
    if mode not in MODES:
        raise NRICError(f"mode must be one of {MODES}, got {mode!r}")
    return int(n_frames)


def _schedule(K, N):
    """Per frame ``j``: ``(segment, numerator)`` with local time ``numerator / (N - 1)`` in its segment (integers)."""
    seg, num = np.divmod(np.arange(N, dtype=np.int64) * K, N - 1)
    last = seg == K  # the last frame is the last node, not segment K
    seg[last], num[last] = K - 1, N - 1
    return seg, num


def _exact_frames(space, V, Z, settings, seg, num, N, inner):
    """Frames ``inner`` by geodesic subdivision of their segments; returns ``(V, Z, ok, message)``."""
    out_V = np.empty((len(inner), *V.shape[1:]))
    out_Z = np.empty((len(inner), Z.shape[1]))
    ok, messages = True, []
    for s in np.unique(seg[inner]):  # loop over segments with frames inside
        sel = inner[seg[inner] == s]
        g = math.gcd(N - 1, *(int(n) for n in num[sel]))
        M = (N - 1) // g
        res = space.interpolate(V[s], V[s + 1], M, bending_weight=settings["bending_weight"], mu=settings["mu"],
                                lam=settings["lambda"])
        idx = num[sel] // g
        where = np.searchsorted(inner, sel)
        out_V[where], out_Z[where] = res.vertices[idx], res.z[idx]
        if not res.success:
            ok = False
            messages.append(f"segment {s} ({M} steps): {res.message}")
    return out_V, out_Z, ok, "; ".join(messages)


def _spline_frames(space, V, Z, K, seg, num, N, inner):
    """Frames ``inner`` from the cubic NRIC spline through the nodes, reconstructed by least squares; returns
    ``(V, Z, ok, message, z_spline)``."""
    from scipy.interpolate import CubicSpline

    from .geodesic import _kabsch
    from .reconstruct import reconstruct

    E = space.topo.n_edges
    Zu = Z.copy()
    Zu[:, E:] = np.unwrap(Zu[:, E:], axis=0)  # a hinge through +-pi must not jump by 2 pi between nodes
    spline = CubicSpline(np.arange(K + 1) / K, Zu, axis=0)
    t = (seg[inner] * (N - 1) + num[inner]) / (K * (N - 1))
    Zs = spline(t)
    out_V = np.empty((len(inner), *V.shape[1:]))
    out_Z = np.empty_like(Zs)
    ok, bad = True, []
    V_prev = None
    for i, j in enumerate(inner):  # loop over frames
        s, r = int(seg[j]), num[j] / (N - 1)
        near = V[s] if r <= 0.5 else V[s + 1]
        start = near if V_prev is None or seg[inner[i - 1]] != s else V_prev
        rec = reconstruct(Zs[i], space.topo, method="least_squares", like=near, V0=start)
        X = np.asarray(rec.V, np.float64)
        if not (rec.success and np.all(np.isfinite(X))):
            ok = False
            bad.append(int(j))
            if not np.all(np.isfinite(X)):
                X = near.copy()
        R, tr = _kabsch(X, (1 - r) * V[s] + r * V[s + 1])
        out_V[i] = X @ R + tr
        V_prev = out_V[i]
        zf = space.nric(out_V[i])
        zf[E:] = Zs[i, E:] + np.angle(np.exp(1j * (zf[E:] - Zs[i, E:])))  # unwrapped as the spline
        out_Z[i] = zf
    message = "" if ok else f"least-squares reconstruction did not converge for frames {bad}"
    return out_V, out_Z, ok, message, Zs


def _fine_energy(energy, Zf):
    with torch.no_grad():
        w = energy.value(torch.from_numpy(Zf[:-1]), torch.from_numpy(Zf[1:]), check=False).numpy()
    return float((len(Zf) - 1) * w.sum())


def resample(space, path, n_frames: int, *, mode: str = "exact", error: bool = False, bending_weight=None,
             bending_ratio=None) -> ResampleResult:
    """``n_frames`` shapes along a solved path (see :mod:`nric.resample`).

    Parameters
    ----------
    space : ShapeSpace
    path : InterpolationResult or (n_steps + 1, n_vertices, 3) float array
    n_frames : int
        ``>= 2``; ``n_steps + 1`` returns the path's shapes.
    mode : {"exact", "spline"}
    error : bool
        Also compute the other mode and report the spline's error against the exact frames.
    bending_weight, bending_ratio : float, optional
        The energy of the subdivision geodesics and of the reported energies: default that of the
        InterpolationResult, else resolved from the path's ends.

    Returns
    -------
    ResampleResult
    """
    from .transport import _path_arrays

    t0 = time.perf_counter()
    N = _check(n_frames, mode)
    V, Z, settings = _path_arrays(space, path, bending_weight, bending_ratio)
    K = len(V) - 1
    seg, num = _schedule(K, N)
    at_node = num % (N - 1) == 0
    nodes = np.where(at_node, seg + num // (N - 1), -1)
    inner = np.flatnonzero(~at_node)
    frames = np.empty((N, *V.shape[1:]))
    Zf = np.empty((N, Z.shape[1]))
    frames[at_node], Zf[at_node] = V[nodes[at_node]], Z[nodes[at_node]]  # the nodes, bit for bit
    success, message = True, ""
    exact = spline = None
    timing = {}
    if len(inner) and (mode == "exact" or error):
        tm = time.perf_counter()
        exact = _exact_frames(space, V, Z, settings, seg, num, N, inner)
        timing["exact"] = time.perf_counter() - tm
    if len(inner) and (mode == "spline" or error):
        tm = time.perf_counter()
        spline = _spline_frames(space, V, Z, K, seg, num, N, inner)
        timing["spline"] = time.perf_counter() - tm
    chosen = exact if mode == "exact" else spline
    if chosen is not None:
        frames[inner], Zf[inner] = chosen[0], chosen[1]
        success, message = chosen[2], chosen[3]
    energy = space.energy(settings["bending_weight"], settings["mu"], settings["lambda"])
    report_error = None
    if error:
        report_error = _compare(space, energy, frames, Zf, inner, exact, spline, mode)
    if success:
        what = ("geodesic subdivision of each segment" if mode == "exact" else
                "cubic NRIC spline through the nodes, reconstructed by least squares")
        message = (f"{N} frames from {K + 1} shapes: {int(at_node.sum())} nodes, {len(inner)} by {what}"
                   if len(inner) else f"{N} frames from {K + 1} shapes: every frame is a node")
    timing["total"] = time.perf_counter() - t0
    if not success:
        warnings.warn(f"resample: {message}", ConvergenceWarning, stacklevel=3)
    return ResampleResult(
        vertices=frames, z=Zf, times=np.arange(N) / (N - 1), nodes=nodes, mode=mode, n_steps=K,
        path_energy=_fine_energy(energy, Zf), success=bool(success), message=message, wall_time_s=timing,
        error=report_error,
        settings={k: settings[k] for k in ("bending_weight", "bending_weight_source", "bending_ratio", "mu",
                                           "lambda")})


def _compare(space, energy, frames, Zf, inner, exact, spline, mode):
    """The spline frames against the exact ones (see :class:`ResampleResult`)."""
    from .geodesic import _kabsch

    N = len(frames)
    V_exact, Z_exact = frames.copy(), Zf.copy()
    V_spline, Z_spline = frames.copy(), Zf.copy()
    G_max = 0.0
    if len(inner):
        V_exact[inner], Z_exact[inner] = exact[0], exact[1]
        V_spline[inner], Z_spline[inner] = spline[0], spline[1]
        G = space.constraints().values(torch.from_numpy(np.ascontiguousarray(spline[4]))).numpy()
        G_max = float(np.abs(G).max(initial=0.0))
    diag = float(np.linalg.norm(np.ptp(frames[0], axis=0)))
    dev = np.zeros(N)
    for j in inner:  # loop over frames
        R, t = _kabsch(V_spline[j], V_exact[j])
        dev[j] = float(np.linalg.norm(V_spline[j] @ R + t - V_exact[j], axis=1).max()) / diag
    e_exact, e_spline = _fine_energy(energy, Z_exact), _fine_energy(energy, Z_spline)
    return {"compared": "spline against exact", "max_vertex_deviation": float(dev.max(initial=0.0)),
            "vertex_deviation": [float(d) for d in dev], "path_energy_exact": e_exact,
            "path_energy_spline": e_spline, "energy_excess": e_spline - e_exact,
            "relative_energy_excess": (e_spline - e_exact) / e_exact if e_exact > 0 else 0.0,
            "max_integrability_violation": G_max}

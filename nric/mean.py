"""The elastic mean of shapes of one connectivity: the shape closest to all of them in the shell energy.

Given inputs ``z_1 .. z_n`` (NRIC of meshes with one connectivity) and weights ``w_i``, the mean is

    z* = argmin_z  sum_i w_i W[z_i, z]    subject to  G(z) = 0,

each input the *undeformed* argument of the shell energy ``W`` (NRIC.md §5, §7 "NRICMean"; Heeren et al. 2014)
and ``G`` the integrability conditions of the one unknown shape. It is the star problem of
:class:`nric.path.NRICShapeProblem`: fixed shapes ``0 .. n - 1``, one free shape ``n`` and pairs ``(i, n)`` of
weight ``w_i``, solved by KKT-Newton (:func:`nric.optim.kkt_newton`) with the KKT ordering and symbolic analysis
of its :class:`nric.ShapeSpace` reused. Whatever the number of inputs, the Hessian is one shape's (``n`` pair
Hessians summed into one block), so a mean of 10 poses costs about one shape's factorisation per Newton step.

Choices (and why):

* **Weights** are used as given (``sum_i w_i W``, not normalised; the minimiser does not depend on their scale,
  the reported energy does); default ``1 / n``. Each must be finite and ``>= 0``, at least one ``> 0``.
* **Bending weight**: given, from a bending ratio, or the default of :func:`nric.regime.resolve_shapes_bending_weight`,
  which counts every input alike (mean bounding-box diagonal, mean edge length), so it depends neither on the
  inputs' order nor on a rigid motion of any of them.
* **Start**: ``"medoid"`` (default): the input with the least ``sum_j w_j W[z_j, z_i]``, a feasible start (``n``
  batched evaluations of ``n`` energies each, memory linear in ``n``). ``"average"`` (the reference code's): the
  weighted average of the inputs' NRIC; lengths so averaged still satisfy every triangle inequality (they are
  linear), so the energy is finite there, but the average is not integrable in general and KKT-Newton starts
  from an infeasible point: faster where the poses are close (10 poses of a 5186-vertex capsule: 3-4 against
  4-5 iterations), but measured to fail on poses far apart (a limb bent by 0, 45 and 135 degrees: no
  convergence in 100 iterations, against 13 from the medoid). Or positions ``(n_vertices, 3)``.
* **Placement** of the reconstructed mean (frames method, exact for integrable NRIC): ``"inputs"`` (default)
  the rigid motion, per connected component, that fits it best to all inputs as placed, ``min sum_i w_i
  |R V + t - V_i|^2`` (Kabsch onto the weighted average of the inputs' positions): independent of the inputs'
  order and moving with them when all move rigidly together; or an input's index, to lie on that input.
* Meshes that are not simply connected (annuli, tori): vertex integrability does not make NRIC a mesh's there,
  so, as :func:`nric.interpolate` does, the NRIC mean only starts the same problem in vertex positions (with a
  warning), whose result is exact for every topology.

References
----------
Heeren, Rumpf, Schröder, Wardetzky, Wirth. Exploring the geometry of the space of shells. CGF 33(5) (2014).
Sassen, Heeren, Hildebrandt, Rumpf. Geometric optimization using nonlinear rotation-invariant coordinates.
CAGD 77 (2020) 101829.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch

from .errors import ConvergenceWarning, MeshValidationError, NRICError
from .topology import check_same_connectivity

__all__ = ["MeanResult", "elastic_mean", "check_mean_options", "mean_problem", "MEAN_STARTS", "MEAN_PLACEMENTS"]

MEAN_STARTS = ("average", "medoid")
MEAN_PLACEMENTS = ("inputs",)


@dataclass
class MeanResult:
    """The elastic mean of ``n_inputs`` shapes.

    Attributes
    ----------
    vertices : (n_vertices, 3) float64 array
        Positions of the mean, rigidly placed (see ``settings["placement"]``).
    faces : (n_faces, 3) int64 array
    z : (2 * n_edges,) float64 array
        NRIC of the mean as the solver left it.
    weights : (n_inputs,) float64 array
        ``w_i`` as used.
    energy : float
        ``sum_i w_i W[z_i, z(V)]``, on the NRIC of the output mesh (what is reported is what was written).
    input_energies : (n_inputs,) float64 array
        ``W[z_i, z(V)]`` of every input (the input undeformed), without the weights; with
        ``input_energies_membrane`` and ``input_energies_bending`` its two summands.
    max_integrability_violation : float
        ``max |G(z)|``.
    optimality : float
        The solver's ``max |grad L|`` (absolute).
    success, message : bool, str
    iterations, n_factorizations : int
    wall_time_s : dict
        ``setup`` (space, problem, ordering and symbolic analysis), ``optimisation``, ``reconstruction``, ``total``.
    settings : dict
        ``bending_weight``, ``bending_weight_source``, ``bending_ratio``, ``mu``, ``lambda``, ``start``,
        ``placement``, ``tol``, ``max_iter``, ``max_time``.
    history : list of dict
        One record per solver iteration (``iteration``, ``f``, ``violation``, ``optimality``, ``time``).
    factorization_backend : str or None
    solver : str
        ``"kkt"``, or ``"kkt+nodal"`` where the NRIC mean was refined in vertex positions; None where no solve ran.
    """

    vertices: np.ndarray
    faces: np.ndarray
    z: np.ndarray
    weights: np.ndarray
    energy: float
    input_energies: np.ndarray
    max_integrability_violation: float
    optimality: float
    success: bool
    message: str
    iterations: int
    n_factorizations: int
    wall_time_s: dict
    settings: dict = field(default_factory=dict)
    solver_result: object = None
    input_energies_membrane: np.ndarray | None = None
    input_energies_bending: np.ndarray | None = None
    history: list = field(default_factory=list)
    factorization_backend: str | None = None
    solver: str = "kkt"

    def __post_init__(self):
        if self.factorization_backend is None and self.solver_result is not None:
            self.factorization_backend = getattr(getattr(self.solver_result, "stats", None), "spd_backend", None)

    @property
    def n_inputs(self) -> int:
        return len(self.weights)

    def report(self) -> dict:
        """Plain-JSON summary (the CLI's report file); values that are not finite are ``null``."""
        from .geodesic import _HISTORY_KEYS, _finite_or_null, _floats

        return _finite_or_null({
            "method": "elastic-mean",
            "solver": self.solver,
            "n_inputs": self.n_inputs,
            "n_vertices": int(self.vertices.shape[0]),
            "n_edges": len(self.z) // 2,
            "n_faces": int(len(self.faces)),
            "weights": _floats(self.weights),
            "energy": float(self.energy),
            "input_energies": _floats(self.input_energies),
            "input_energies_membrane": _floats(self.input_energies_membrane),
            "input_energies_bending": _floats(self.input_energies_bending),
            "max_integrability_violation": float(self.max_integrability_violation),
            "optimality": float(self.optimality),
            "iterations": int(self.iterations),
            "n_factorizations": int(self.n_factorizations),
            "wall_time_s": {k: float(v) for k, v in self.wall_time_s.items()},
            "success": bool(self.success),
            "message": self.message,
            "factorization_backend": self.factorization_backend,
            "settings": self.settings,
            "history": [{k: float(v) if k != "iteration" else int(v) for k, v in h.items() if k in _HISTORY_KEYS}
                        for h in self.history],
        })


# ---------------------------------------------------------------------------------------------- validation
def check_mean_options(n_inputs: int, *, weights=None, start="medoid", placement="inputs", bending_weight=None,
                       bending_ratio=None, mu=1.0, lam=1.0, tol=None, max_iter=None, max_time=None) -> np.ndarray:
    """Check the options of :meth:`nric.ShapeSpace.mean`; returns the weights ``(n_inputs,)`` as float64.

    Every message begins with the name of the argument it is about (the CLI maps those names to its flags).

    Raises
    ------
    NRICError
    """
    from .space import check_interpolate_options

    check_interpolate_options(1, bending_weight=bending_weight, bending_ratio=bending_ratio, mu=mu, lam=lam,
                              tol=tol, max_iter=max_iter, max_time=max_time)
    if n_inputs < 1:
        raise NRICError("shapes: expected at least one shape, got none")
    if weights is None:
        w = np.full(n_inputs, 1.0 / n_inputs)
    else:
        try:
            w = np.asarray(weights, np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise NRICError(f"weights must be {n_inputs} numbers, got {weights!r}") from None
        if len(w) != n_inputs:
            raise NRICError(f"weights must be one number per shape ({n_inputs}), got {len(w)}")
        if not np.all(np.isfinite(w)) or np.any(w < 0) or not np.any(w > 0):
            raise NRICError(f"weights must be finite and >= 0, at least one > 0, got {w.tolist()}")
    if isinstance(start, str) and start not in MEAN_STARTS:
        raise NRICError(f"start must be one of {MEAN_STARTS} or positions (n_vertices, 3), got {start!r}")
    if isinstance(placement, str):
        if placement not in MEAN_PLACEMENTS:
            raise NRICError(f"placement must be 'inputs' or the index of an input, got {placement!r}")
    elif isinstance(placement, bool) or not isinstance(placement, (int, np.integer)) or \
            not -n_inputs <= placement < n_inputs:
        raise NRICError(f"placement must be 'inputs' or the index of an input (0 to {n_inputs - 1}), got {placement!r}")
    return w


def _check_inputs(shapes, n_vertices) -> np.ndarray:
    """The inputs as a float64 ``(n_inputs, n_vertices, 3)`` array with finite coordinates."""
    try:
        items = [np.asarray(V) for V in shapes]
    except TypeError:
        raise MeshValidationError(f"shapes: expected a sequence of (n_vertices, 3) positions, got {shapes!r}") from None
    if not items:
        raise NRICError("shapes: expected at least one shape, got none")
    for k, V in enumerate(items):  # loop over inputs
        if V.ndim != 2 or V.shape[1] != 3:
            raise MeshValidationError(f"shapes[{k}]: expected vertex positions of shape (n_vertices, 3), got {V.shape}")
        if len(V) != n_vertices:
            check_same_connectivity(np.zeros((0, 3)), np.zeros((0, 3)), n_vertices, len(V), names=("F", f"shapes[{k}]"))
        if not np.all(np.isfinite(V)):
            bad = int(np.flatnonzero(~np.isfinite(V).all(1))[0])
            raise MeshValidationError(f"shapes[{k}]: coordinates must be finite, vertex {bad} is {V[bad].tolist()}")
    return np.stack([np.asarray(V, np.float64) for V in items])


# ---------------------------------------------------------------------------------------------- the problem
def mean_problem(space, Z_inputs, weights, z_start, *, bending_weight, mu=None, lam=None):
    """``(problem, x0)``: the star :class:`nric.path.NRICShapeProblem` of the mean of ``Z_inputs``
    ``(n_inputs, 2 * n_edges)`` on ``space`` (shapes ``0 .. n - 1`` fixed, shape ``n`` free) and the unknowns of
    ``z_start``. One weight shared by all inputs is applied after the sum, as the path's ``K``."""
    Z_inputs = np.asarray(Z_inputs, np.float64)
    n = len(Z_inputs)
    shapes = np.concatenate([Z_inputs, np.asarray(z_start, np.float64).reshape(1, -1)])
    pairs = np.stack([np.arange(n), np.full(n, n)], axis=1)
    problem = space.problem(shapes, [n], pairs, np.asarray(weights, np.float64), bending_weight=bending_weight,
                            mu=mu, lam=lam)
    problem._kind, problem._free_name, problem._fixed_name = "mean", "the mean", "the inputs"
    return problem, problem.x_from_shapes(shapes)


def _start_nric(start, Z, w, energy, topo):
    """NRIC ``(2E,)`` the solver starts from, and the start's name."""
    from .coords import to_nric

    if isinstance(start, str) and start == "average":
        # The weighted average of the inputs' NRIC (normalised weights: an average, whatever their scale).
        return (w / w.sum()) @ Z, "average"
    if isinstance(start, str):  # "medoid": every input against every input, one batched value-only evaluation
        with torch.no_grad():
            Zt = torch.from_numpy(Z)
            # W[z_j, z_i] at (j, i), one row of n pairs at a time: memory linear in the number of inputs.
            W = np.stack([energy.value(Zt[j].expand_as(Zt), Zt, check=False).numpy() for j in range(len(Z))])
        cost = w @ W
        return Z[int(np.argmin(cost))].copy(), "medoid"
    V0 = np.asarray(start, np.float64)
    if V0.shape != (topo.n_vertices, 3) or not np.all(np.isfinite(V0)):
        raise NRICError(f"start must be one of {MEAN_STARTS} or finite positions of shape {(topo.n_vertices, 3)}, "
                        f"got an array of shape {V0.shape}")
    return to_nric(V0, topo), "positions"


def _same_nric(topo, Z, coordinate_scale) -> bool:
    """Whether every input's NRIC equals the first's to rounding (:func:`nric.region.region_of_change`'s test)."""
    from .region import region_of_change

    return all(region_of_change(topo, Z[0], Zk, rings=0, coordinate_scale=coordinate_scale).n_changed_edges == 0
               for Zk in Z[1:])  # loop over inputs


def _place(V, inputs, w, placement, topo):
    """``V`` moved rigidly (each connected component on its own) onto the inputs (see the module docstring)."""
    from .geodesic import _kabsch

    target = inputs[int(placement)] if not isinstance(placement, str) else np.tensordot(w / w.sum(), inputs, 1)
    out = V.copy()
    labels = topo.vertex_components
    for c in range(topo.n_components):  # loop over components
        sel = labels == c
        R, t = _kabsch(V[sel], target[sel])
        out[sel] = V[sel] @ R + t
    return out


def _refine_in_positions(space, inputs, w, V_start, settings, tol, max_iter, max_time, spd_backend, callback):
    """The same mean over vertex positions (exact for every topology), from ``V_start``; ``(V, SolverResult)``.

    Both arguments of the shell energy may move rigidly without changing it, so the mean is fixed by the gauge
    of :mod:`nric.nodal_path` (six coordinates per component), and the inputs enter as they are."""
    from .energies.nodal import NodalShellEnergy
    from .nodal_path import _gauge_faces, _gauge_transform
    from .optim import kkt_newton
    from .optim.problem import NUMERICAL_ERRORS, failed_result
    from .path import ShapeProblem

    topo = space.topo
    nv, n = topo.n_vertices, len(inputs)
    energy = NodalShellEnergy(topo, bending_weight=settings["bending_weight"], mu=settings["mu"],
                              lam=settings["lambda"])
    gauge = _gauge_faces(topo, V_start)
    p, q, r = gauge.T
    fixed = np.concatenate([3 * p, 3 * p + 1, 3 * p + 2, 3 * q + 1, 3 * q + 2, 3 * r + 2])
    free = np.setdiff1d(np.arange(3 * nv), fixed)
    start = _gauge_transform(V_start, gauge, topo.vertex_components)
    shapes = np.concatenate([inputs.reshape(n, -1), start.reshape(1, -1)])
    pairs = np.stack([np.arange(n), np.full(n, n)], axis=1)
    problem = ShapeProblem(energy, shapes, [n], pairs, w, free, native=lambda Y: Y.reshape(len(Y), nv, 3))
    problem.dof_groups = free // 3  # a vertex's coordinates stay together in the fill-reducing ordering
    x0 = problem.x_from_shapes(shapes)
    kwargs = {"max_time": max_time, "spd_backend": spd_backend, "callback": callback, "warn": False}
    if tol is not None:
        kwargs["tol_optimality"] = tol
    if max_iter is not None:
        kwargs["max_iter"] = max_iter
    try:
        res = kkt_newton(problem, x0, **kwargs)
    except NUMERICAL_ERRORS as exc:
        res = failed_result(x0, problem.objective(x0, 0), 0, exc)
    return problem.shapes(res.x)[n].numpy().reshape(nv, 3), res


def space_mean(space, shapes, weights=None, *, bending_weight=None, bending_ratio=None, mu=None, lam=None,
               start="medoid", placement="inputs", tol=None, max_iter=None, max_time=None, spd_backend=None,
               progress=None, _t0=None) -> MeanResult:
    """:meth:`nric.ShapeSpace.mean` (see there and the module docstring)."""
    from .coords import to_nric
    from .reconstruct import reconstruct
    from .regime import VALIDATED_BENDING_RATIOS, resolve_shapes_bending_weight, shapes_bending_ratio

    t0 = time.perf_counter() if _t0 is None else _t0
    topo = space.topo
    mu = space.mu if mu is None else mu
    lam = space.lam if lam is None else lam
    if not isinstance(shapes, np.ndarray):
        shapes = list(shapes)  # any sequence or iterable of positions
    n_inputs = len(shapes)
    w = check_mean_options(n_inputs, weights=weights, start=start, placement=placement,
                           bending_weight=bending_weight, bending_ratio=bending_ratio, mu=mu, lam=lam, tol=tol,
                           max_iter=max_iter, max_time=max_time)
    inputs = _check_inputs(shapes, topo.n_vertices)
    if bending_weight is None and bending_ratio is None:
        bending_weight, bending_ratio = space.bending_weight, space.bending_ratio
    weight, source = resolve_shapes_bending_weight(inputs, topo.edges, bending_weight, bending_ratio)
    ratio = shapes_bending_ratio(weight, inputs, topo.edges)
    lo, hi = VALIDATED_BENDING_RATIOS
    if weight > 0 and not lo <= ratio <= hi:
        warnings.warn(f"mean: bending ratio {ratio:.3g} (bending_weight {weight:.3g} / mean edge length^2) is "
                      f"outside [{lo:g}, {hi:g}]", UserWarning, stacklevel=3)
    settings = {"bending_weight": weight, "bending_weight_source": source, "bending_ratio": ratio,
                "mu": float(mu), "lambda": float(lam), "tol": tol, "max_iter": max_iter, "max_time": max_time,
                "placement": placement if isinstance(placement, str) else int(placement) % len(inputs)}
    energy = space.energy(weight, mu, lam)
    Z = to_nric(inputs, topo)
    z0, settings["start"] = _start_nric(start, Z, w, energy, topo)
    problem, x0 = mean_problem(space, Z, w, z0, bending_weight=weight, mu=mu, lam=lam)
    callback = None if progress is None else (lambda it, x, info: progress(info))
    backend = space.spd_backend if spd_backend is None else spd_backend
    simply = topo.simply_connected
    sres = sres2 = None
    same = _same_nric(topo, Z, float(np.abs(inputs).max()))
    if same or problem.n == 0:
        # Every input has the first one's NRIC (to rounding): that shape is the mean (from any start the
        # solver would find it, but its relative tolerance has no scale when the gradient vanishes).
        x = problem.x_from_shapes(np.concatenate([Z, Z[:1]])) if same else x0
        success, iters, nfac = True, 0, 0
        message = ("the inputs have the same NRIC (equal, or rigid motions apart): the mean is that shape, nothing "
                   "to solve") if same else "nothing to solve"
        t_setup = time.perf_counter()
    else:
        from .space import _run_solver

        with space.kkt_factorization(problem, backend) as spd:
            t_setup = time.perf_counter()
            # Not simply connected: the NRIC mean only starts the refinement in positions (a looser tolerance).
            sres = _run_solver(problem, x0, "kkt", tol, max_iter, backend, callback, max_time, start_only=not simply,
                               spd=spd)
        x, success, message = sres.x, sres.success, sres.message
        iters, nfac = sres.stats.n_iterations, sres.stats.n_factorizations
    z = problem.shapes(x)[-1].numpy().copy()
    t_opt = time.perf_counter()
    G = space.constraints().values(torch.from_numpy(z)).numpy()
    like = inputs[0 if isinstance(placement, str) else int(placement)]
    if simply and float(np.abs(G).max(initial=0.0)) <= 1e-8:
        rec = reconstruct(z, topo, method="frames", like=like)
    else:
        rec = reconstruct(z, topo, method="least_squares", V0=like, like=like)
    V = np.asarray(rec.V, np.float64)
    if not rec.success or not np.all(np.isfinite(V)):
        success = False
        message += f"; the mean could not be reconstructed ({rec.message})"
        if not np.all(np.isfinite(V)):
            V = like.copy()  # never write NaN
    if not simply and np.all(np.isfinite(V)):
        warnings.warn(f"mean: the mesh is not simply connected (genus {topo.genus}, {topo.n_boundary_loops} "
                      "boundary loops); the NRIC mean is refined in vertex positions", UserWarning, stacklevel=3)
        left = None if max_time is None else max(max_time - (time.perf_counter() - t_setup), 1.0)
        V, sres2 = _refine_in_positions(space, inputs, w, V, settings, tol, max_iter, left, backend, callback)
        success = sres2.success
        message = f"NRIC: {message}; refined in positions (not simply connected): {sres2.message}"
        iters += sres2.stats.n_iterations
        nfac += sres2.stats.n_factorizations
        z = to_nric(V, topo)
        G = space.constraints().values(torch.from_numpy(z)).numpy()
    V = _place(V, inputs, w, placement, topo)
    t_rec = time.perf_counter()

    zV = torch.from_numpy(to_nric(V, topo))
    Zt = torch.from_numpy(Z)
    with torch.no_grad():
        values = energy.value(Zt, zV[None], check=False).numpy()
        parts = energy.terms(Zt, zV[None], check=False)
    total = float(w @ values)
    if not np.isfinite(total):
        success = False
        message += "; the energy of the mean is not finite (a triangle collapsed or turned over)"
    history = [] if sres is None else list(sres.stats.history)
    if sres2 is not None:
        offset = history[-1]["iteration"] + 1 if history else 0
        history += [dict(h, iteration=h["iteration"] + offset) for h in sres2.stats.history]
    last = sres2 if sres2 is not None else sres
    if not success:
        warnings.warn(f"mean: {message}", ConvergenceWarning, stacklevel=3)
    return MeanResult(
        vertices=V, faces=topo.faces.copy(), z=z, weights=w, energy=total, input_energies=values,
        max_integrability_violation=float(np.abs(G).max(initial=0.0)),
        optimality=float(last.optimality) if last is not None else 0.0, success=bool(success), message=message,
        iterations=int(iters), n_factorizations=int(nfac),
        wall_time_s={"setup": t_setup - t0, "optimisation": t_opt - t_setup, "reconstruction": t_rec - t_opt,
                     "total": time.perf_counter() - t0},
        settings=settings, solver_result=last, input_energies_membrane=parts["membrane"].numpy(),
        input_energies_bending=parts["bending"].numpy(), history=history,
        solver=None if sres is None else ("kkt+nodal" if sres2 is not None else "kkt"))


def elastic_mean(shapes, F, weights=None, **options) -> MeanResult:
    """The elastic mean of ``shapes`` (same faces ``F``): ``ShapeSpace(F).mean(shapes, weights, **options)``.

    Make the :class:`nric.ShapeSpace` once to take several means of one connectivity: a second mean with the same
    number of inputs skips the set-up (ordering, symbolic analysis).
    """
    from .space import ShapeSpace

    t0 = time.perf_counter()
    space = ShapeSpace(F, spd_backend=options.pop("spd_backend", "auto"))
    return space.mean(shapes, weights, _t0=t0, **options)

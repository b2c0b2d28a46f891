"""Implicit differentiation of stationary points, to any order, for solvers that run outside autograd.

A *stationary problem* is a scalar torch function ``S(y, *params)`` and a numerical solver that returns a point
``y*`` with ``grad_y S(y*, params) = 0``, together with the symmetric linear algebra of ``A = d2S/dy2`` there
(a factorisation, a Schur complement, a gauge: whatever the problem needs). By the implicit function theorem

    dy*/dp = -A^+ d2S/dy dp,      so a vector-Jacobian product is   p_bar = -d/dp (w . grad_y S(y*, p)),
                                                                     w = A^+ y_bar.

Both the least-squares decoder (``S`` = half the squared NRIC residual of positions, ``y`` the positions) and the
differentiable geodesic (``S`` = the Lagrangian ``f - lam . c`` of the path problem, ``y = (x, lam)``) are such
problems.

How the backward stays differentiable
-------------------------------------
* ``w = A^+ y_bar`` is itself a custom Function (:class:`_SymmetricSolve`) whose backward is another solve with
  the same factorisation, ``a = A^+ w_bar``, plus ``-d/dtheta (a . A(theta) w)`` for the quantities ``theta``
  the matrix depends on; ``A(theta) w`` is a Hessian-vector product in torch.
* The partial derivatives "with ``y*`` held fixed" are taken with :mod:`torch.func` transforms, which treat the
  closure variables as constants at their level while the ordinary autograd graph keeps tracking them. So the
  saved ``y*`` (an output of the solve) stays connected to the parameters, and double backward differentiates
  through the solve again: second derivatives of the stationary point come out exact, with the same
  factorisation and no new solver run.

``A^+`` is whatever symmetric (pseudo-)inverse the problem's ``solve`` implements: a gauge that fixes some
coordinates (rows and columns removed) or a minimum-norm solve along redundant constraints. The formulas above
need only that ``solve`` is linear, symmetric and exact on the right-hand sides that occur.
"""

from __future__ import annotations

import torch
from torch.func import grad as func_grad

__all__ = ["StationaryProblem", "stationary_point", "solve_symmetric"]


class StationaryProblem:
    """Interface of a stationary problem; subclasses implement the three methods.

    ``objective(y, params)``
        ``S(y, *params)`` as a differentiable scalar torch expression (``params`` a tuple of tensors).
    ``solve_point(params)``
        The numerical solve: ``y*`` as a detached tensor (no autograd), for detached ``params``.
    ``solve_linear(rhs)``
        ``A^+ rhs`` at the last point from :meth:`solve_point` (a detached tensor like ``rhs``).
    """

    def objective(self, y, params):  # pragma: no cover - interface
        raise NotImplementedError

    def solve_point(self, params):  # pragma: no cover - interface
        raise NotImplementedError

    def solve_linear(self, rhs):  # pragma: no cover - interface
        raise NotImplementedError

    # ------------------------------------------------------------------ derivatives in torch
    def gradient(self, y, params):
        """``grad_y S(y, params)``, differentiable in ``y`` and ``params`` (any order)."""
        return func_grad(lambda y_: self.objective(y_, params))(y)

    def hessian_vector(self, y, params, v):
        """``A(y, params) v = d2S/dy2 v``, differentiable in ``y``, ``params`` and ``v`` (any order)."""
        return func_grad(lambda y_: (self.gradient(y_, params) * v).sum())(y)


def _partials(fn, tensors, needs):
    """Gradients of the scalar ``fn(*tensors)`` with respect to the tensors flagged in ``needs`` (None elsewhere),
    each taken with the others held fixed at this transform level (torch.func), so that ordinary autograd can
    still differentiate the result with respect to everything."""
    argnums = tuple(k for k, need in enumerate(needs) if need)
    out = [None] * len(tensors)
    if argnums:
        for k, g in zip(argnums, func_grad(fn, argnums=argnums)(*tensors)):  # one reverse pass for all of them
            out[k] = g
    return out


class _SymmetricSolve(torch.autograd.Function):
    """``w = A(y, params)^+ rhs`` with the problem's factorisation; differentiable in ``rhs``, ``y`` and ``params``."""

    @staticmethod
    def forward(rhs, problem, y, *params):
        return problem.solve_linear(rhs.detach())

    @staticmethod
    def setup_context(ctx, inputs, output):
        _, problem, y, *params = inputs
        ctx.problem = problem
        ctx.n_params = len(params)
        ctx.save_for_backward(y, output, *params)

    @staticmethod
    def backward(ctx, w_bar):
        y, w, *params = ctx.saved_tensors
        problem = ctx.problem
        a = _SymmetricSolve.apply(w_bar, problem, y, *params)  # A is symmetric: the adjoint solve is a solve
        needs_y = ctx.needs_input_grad[2]
        needs_p = ctx.needs_input_grad[3:]
        grads_y, grads_p = None, [None] * ctx.n_params
        if needs_y or any(needs_p):
            # d(A^+ rhs) = -A^+ dA A^+ rhs, so theta_bar = -d/dtheta (a . A(theta) w).
            def contraction(y_, *params_):
                return (a * problem.hessian_vector(y_, tuple(params_), w)).sum()

            parts = _partials(contraction, (y, *params), (needs_y, *needs_p))
            grads_y = None if parts[0] is None else -parts[0]
            grads_p = [None if g is None else -g for g in parts[1:]]
        return (a, None, grads_y, *grads_p)


def solve_symmetric(rhs, problem: StationaryProblem, y, params):
    """``A^+ rhs`` at ``(y, params)`` as a differentiable torch operation (see :class:`_SymmetricSolve`)."""
    return _SymmetricSolve.apply(rhs, problem, y, *params)


class _StationaryPoint(torch.autograd.Function):
    """``params -> y*`` through the problem's numerical solver, with the implicit-function backward."""

    @staticmethod
    def forward(problem, *params):
        return problem.solve_point(tuple(p.detach() for p in params))

    @staticmethod
    def setup_context(ctx, inputs, output):
        problem, *params = inputs
        ctx.problem = problem
        ctx.save_for_backward(output, *params)

    @staticmethod
    def backward(ctx, y_bar):
        y, *params = ctx.saved_tensors
        problem = ctx.problem
        needs = ctx.needs_input_grad[1:]
        if not any(needs):
            return (None,) * (1 + len(params))
        w = _SymmetricSolve.apply(y_bar, problem, y, *params)

        def contraction(*params_):
            return (w * problem.gradient(y, tuple(params_))).sum()

        parts = _partials(contraction, tuple(params), needs)
        return (None, *(None if g is None else -g for g in parts))


def stationary_point(problem: StationaryProblem, params):
    """``y*(params)`` from ``problem.solve_point``, differentiable (to any order) by implicit differentiation.

    Parameters
    ----------
    problem : StationaryProblem
    params : tuple of tensors
        What ``S`` depends on besides ``y``; gradients flow to those that require them.

    Returns
    -------
    y : tensor
        The solver's stationary point.
    """
    return _StationaryPoint.apply(problem, *params)

"""Local transition quaternions: values against the acos form, closed-form derivatives against finite
differences and autograd, the custom Function under gradcheck / gradgradcheck / forward mode."""

from __future__ import annotations

import pytest
import torch

from conftest import TOL
from nric.quaternion import qmul, qx, qz
from nric.rotations import corner_angle_derivatives, local_quaternion, local_quaternion_derivatives
from nric.triangle import corner_angle, cos_angle


def random_inputs(n=40, seed=0, dtype=torch.float64):
    """``(theta, a, b, c)`` of valid, non-degenerate triangles and angles over the full range."""
    g = torch.Generator().manual_seed(seed)
    theta = (torch.rand(n, generator=g, dtype=dtype) * 2 - 1) * 3.0
    a = 0.5 + 1.5 * torch.rand(n, generator=g, dtype=dtype)
    b = 0.5 + 1.5 * torch.rand(n, generator=g, dtype=dtype)
    lo, hi = (a - b).abs(), a + b
    t = 0.1 + 0.8 * torch.rand(n, generator=g, dtype=dtype)
    c = lo + t * (hi - lo)
    return theta, a, b, c


def rel_err(x, ref):
    return float((x - ref).abs().max() / ref.abs().max().clamp_min(1e-300))


def central_difference(f, x, h=1e-6):
    """``d f(x) / d x[..., v]`` stacked on a new axis ``-2`` (``x`` of shape ``(..., 4)``)."""
    cols = []
    for v in range(x.shape[-1]):
        e = torch.zeros_like(x)
        e[..., v] = h
        cols.append((f(x + e) - f(x - e)) / (2 * h))
    return torch.stack(cols, dim=-2)


def as_x(theta, a, b, c):
    return torch.stack([theta, a, b, c], dim=-1)


def test_quaternion_matches_acos_form():
    theta, a, b, c = random_inputs()
    q = local_quaternion(theta, a, b, c)
    ref = qmul(qx(theta), qz(torch.acos(cos_angle(a, b, c))))
    assert rel_err(q, ref) <= 1e-14
    assert torch.allclose(q.norm(dim=-1), torch.ones_like(theta), atol=1e-15)
    (q0,) = local_quaternion_derivatives(theta, a, b, c, order=0)
    assert torch.equal(q0, q)


def test_quaternion_symmetric_in_the_corner_sides():
    theta, a, b, c = random_inputs(seed=1)
    # Equal up to the rounding of (c - a) + b versus (c - b) + a.
    assert rel_err(local_quaternion(theta, a, b, c), local_quaternion(theta, b, a, c)) <= 1e-15


def test_first_derivatives_vs_finite_differences_and_autograd():
    x = as_x(*random_inputs(seed=2))
    _, dq = local_quaternion_derivatives(*x.unbind(-1), order=1)
    q_of = lambda y: local_quaternion_derivatives(*y.unbind(-1), order=0)[0]  # noqa: E731
    assert rel_err(dq, central_difference(q_of, x)) <= TOL.fd_rel
    auto = torch.autograd.functional.jacobian(lambda y: q_of(y).sum(0), x)  # (4 comps, n, 4 vars)
    assert rel_err(dq, auto.permute(1, 2, 0)) <= TOL.autograd


def test_second_derivatives_vs_finite_differences_and_autograd():
    x = as_x(*random_inputs(seed=3))
    _, _, d2q = local_quaternion_derivatives(*x.unbind(-1), order=2)
    dq_of = lambda y: local_quaternion_derivatives(*y.unbind(-1), order=1)[1]  # noqa: E731
    fd = central_difference(dq_of, x)  # (n, u, v, 4)
    assert rel_err(d2q, fd.transpose(-3, -2)) <= TOL.fd_rel
    assert rel_err(d2q, d2q.transpose(-3, -2)) <= 1e-15
    auto = torch.autograd.functional.jacobian(lambda y: dq_of(y).sum(0), x)  # (v, 4 comps, n, u)
    assert rel_err(d2q, auto.permute(2, 0, 3, 1)) <= TOL.autograd
    _, dq1 = local_quaternion_derivatives(*x.unbind(-1), order=1)
    _, dq2, _ = local_quaternion_derivatives(*x.unbind(-1), order=2)
    assert torch.equal(dq1, dq2)


def test_corner_angle_derivatives_vs_kahan_angle_autograd():
    _, a, b, c = random_inputs(seed=4)
    x = torch.stack([a, b, c], -1)
    grad, hess = corner_angle_derivatives(a, b, c, order=2)
    angle = lambda y: corner_angle(*y.unbind(-1)).sum()  # noqa: E731
    assert rel_err(grad, torch.autograd.functional.jacobian(angle, x)) <= TOL.autograd
    auto_hess = torch.autograd.functional.hessian(angle, x)  # (n, 3, n, 3), block diagonal
    idx = torch.arange(len(a))
    assert rel_err(hess, auto_hess[idx, :, idx, :]) <= 1e-9
    assert torch.equal(corner_angle_derivatives(a, b, c, order=1), grad)


def test_gradcheck_and_gradgradcheck():
    inputs = tuple(t[:6].clone().requires_grad_() for t in random_inputs(seed=5))
    assert torch.autograd.gradcheck(local_quaternion, inputs, check_forward_ad=True)
    assert torch.autograd.gradgradcheck(local_quaternion, inputs)


def test_torch_func_transforms():
    x = as_x(*random_inputs(n=5, seed=6))
    f = lambda y: local_quaternion(*y.unbind(-1))  # noqa: E731
    rev = torch.func.jacrev(f)(x)
    fwd = torch.func.jacfwd(f)(x)
    ref = torch.autograd.functional.jacobian(f, x)
    assert rel_err(rev, ref) <= TOL.autograd and rel_err(fwd, ref) <= TOL.autograd
    hess = torch.func.hessian(lambda y: f(y).sum())(x)
    assert rel_err(hess, torch.autograd.functional.hessian(lambda y: f(y).sum(), x)) <= TOL.autograd


def test_broadcasting_and_python_numbers():
    theta = torch.linspace(-1, 1, 5, dtype=torch.float64)[:, None]
    a = torch.tensor([1.0, 1.2, 0.9], dtype=torch.float64)
    q = local_quaternion(theta, a, 1.1, 1.3)
    assert q.shape == (5, 3, 4) and q.dtype == torch.float64
    q_full = local_quaternion(theta.expand(5, 3), a.expand(5, 3), torch.full((5, 3), 1.1, dtype=torch.float64),
                              torch.full((5, 3), 1.3, dtype=torch.float64))
    assert torch.equal(q, q_full)
    q_, dq, d2q = local_quaternion_derivatives(theta, a, 1.1, 1.3, order=2)
    assert q_.shape == (5, 3, 4) and dq.shape == (5, 3, 4, 4) and d2q.shape == (5, 3, 4, 4, 4)


def test_float32_stays_float32():
    theta, a, b, c = (t.float() for t in random_inputs(seed=7))
    q = local_quaternion(theta.requires_grad_(), a, b, c)
    assert q.dtype == torch.float32
    q.sum().backward()
    assert theta.grad.dtype == torch.float32
    outs = local_quaternion_derivatives(theta.detach(), a, b, c, order=2)
    assert all(o.dtype == torch.float32 for o in outs)


def test_invalid_triangle_gives_nan():
    theta = torch.full((3,), 0.3, dtype=torch.float64)
    a = torch.tensor([1.0, 1.0, 1.0], dtype=torch.float64)
    b = torch.tensor([1.0, 1.0, 3.5], dtype=torch.float64)
    c = torch.tensor([1.5, 2.5, 1.0], dtype=torch.float64)  # valid; c > a + b; b > a + c
    assert torch.isnan(local_quaternion(theta, a, b, c)).any(-1).tolist() == [False, True, True]


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="order"):
        local_quaternion_derivatives(0.1, 1.0, 1.0, 1.0, order=3)
    with pytest.raises(ValueError, match="order"):
        corner_angle_derivatives(1.0, 1.0, 1.0, order=0)
    with pytest.raises(TypeError, match="theta: expected a floating-point tensor"):
        local_quaternion(torch.tensor([1]), 1.0, 1.0, 1.0)

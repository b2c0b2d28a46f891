"""Unit quaternions ``q = (w, x, y, z)`` as ``(..., 4)`` torch tensors; ``qmul`` is the Hamilton product.

``qmul(q1, q2)`` composes rotations like ``R1 @ R2``. All functions are plain differentiable torch ops.
"""

from __future__ import annotations

import torch

__all__ = ["qmul", "qconj", "qx", "qz", "qx_half", "qz_half", "quat_to_matrix", "identity_quat"]


def qmul(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``p (x) q`` of ``(..., 4)`` tensors (broadcasting)."""
    pw, px, py, pz = p.unbind(-1)
    qw, qx_, qy, qz_ = q.unbind(-1)
    return torch.stack(
        [
            pw * qw - px * qx_ - py * qy - pz * qz_,
            pw * qx_ + px * qw + py * qz_ - pz * qy,
            pw * qy - px * qz_ + py * qw + pz * qx_,
            pw * qz_ + px * qy - py * qx_ + pz * qw,
        ],
        dim=-1,
    )


def qconj(q: torch.Tensor) -> torch.Tensor:
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def qx_half(c: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Rotation about x from the half-angle cosine and sine: ``(c, s, 0, 0)``."""
    zero = torch.zeros_like(c)
    return torch.stack([c, s, zero, zero], dim=-1)


def qz_half(c: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Rotation about z from the half-angle cosine and sine: ``(c, 0, 0, s)``."""
    zero = torch.zeros_like(c)
    return torch.stack([c, zero, zero, s], dim=-1)


def qx(phi: torch.Tensor) -> torch.Tensor:
    """Active right-handed rotation by ``phi`` about the x axis."""
    return qx_half(torch.cos(phi / 2), torch.sin(phi / 2))


def qz(phi: torch.Tensor) -> torch.Tensor:
    """Active right-handed rotation by ``phi`` about the z axis."""
    return qz_half(torch.cos(phi / 2), torch.sin(phi / 2))


def identity_quat(shape, dtype=torch.float64, device=None) -> torch.Tensor:
    q = torch.zeros(*shape, 4, dtype=dtype, device=device)
    q[..., 0] = 1.0
    return q


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` rotation matrix of unit quaternions ``(..., 4)``."""
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)

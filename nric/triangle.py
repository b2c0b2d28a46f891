"""Triangle quantities from edge lengths alone (the intrinsic side of NRIC).

All functions take broadcastable torch tensors of side lengths and are differentiable torch expressions.
Invalid triangles (a triangle inequality fails) give NaN, never a silently wrong number; callers decide
whether that is an error or ``+inf`` energy.

References
----------
W. Kahan, Miscalculating area and angles of a needle-like triangle (2014): the sorted, bracketed forms.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = [
    "sorted_sides",
    "area_from_sorted_sides",
    "triangle_area",
    "heron_area",
    "corner_angle",
    "cos_angle",
    "half_angle_cos_sin",
    "area_gradient",
    "triangle_inequality_margin",
]


def sorted_sides(a, b, c):
    """``(longest, middle, shortest)`` elementwise, by three compare-and-swap steps.

    Each output takes its value (and its derivatives) from exactly one input, also at ties, so first *and*
    second derivatives are right; ``torch.maximum`` would split the gradient at ties and break the Hessian.
    """
    swap = a < b
    hi, lo = torch.where(swap, b, a), torch.where(swap, a, b)
    swap = hi < c
    longest, rest = torch.where(swap, c, hi), torch.where(swap, hi, c)
    swap = lo < rest
    middle, shortest = torch.where(swap, rest, lo), torch.where(swap, lo, rest)
    return longest, middle, shortest


def area_from_sorted_sides(l1, l2, l3):
    """Kahan's bracketed Heron product for ``l1 >= l2 >= l3``; NaN if the triangle inequality fails."""
    d = l1 - l2
    p = (l1 + (l2 + l3)) * (l3 - d) * (l3 + d) * (l1 + (l2 - l3))
    return 0.25 * torch.sqrt(p)


def triangle_area(a, b, c):
    """Area by Kahan's sorted Heron formula: accurate for needles and slivers; NaN if invalid."""
    return area_from_sorted_sides(*sorted_sides(a, b, c))


def heron_area(a, b, c):
    """Area by the unsorted Heron product (cheaper; used where the formula is written this way)."""
    p = (a + (b + c)) * (c - (a - b)) * (c + (a - b)) * (a + (b - c))
    return 0.25 * torch.sqrt(p)


def corner_angle(a, b, c):
    """Interior angle opposite side ``c`` (between sides ``a`` and ``b``) by Kahan's formula; NaN if invalid."""
    hi = torch.maximum(a, b)
    lo = torch.minimum(a, b)
    mu = torch.where(c > lo, lo - (hi - c), c - (hi - lo))
    num = ((hi - lo) + c) * mu
    den = (hi + (lo + c)) * ((hi - c) + lo)
    return 2.0 * torch.atan(torch.sqrt(num / den))


def cos_angle(a, b, c):
    """``Q(a, b, c) = (a^2 + b^2 - c^2) / (2ab)``: cosine of the angle opposite ``c``."""
    return (a * a + b * b - c * c) / (2.0 * a * b)


def half_angle_cos_sin(a, b, c):
    """``(cos(gamma/2), sin(gamma/2))`` of the angle ``gamma`` opposite ``c``, without any ``acos``.

    ``cos^2(gamma/2) = (a+b+c)(a+b-c)/(4ab)`` and ``sin^2(gamma/2) = (c-a+b)(c+a-b)/(4ab)``; both are
    non-negative for valid triangles and NaN-free for degenerate ones that still satisfy the inequalities.
    """
    four_ab = 4.0 * a * b
    cos_half = torch.sqrt((a + b + c) * (a + b - c) / four_ab)
    sin_half = torch.sqrt((c - a + b) * (c + a - b) / four_ab)
    return cos_half, sin_half


def area_gradient(a, b, c, area=None):
    """``(dA/da, dA/db, dA/dc)`` in closed form, ``dA/da = a (b^2 + c^2 - a^2) / (8 A)``."""
    if area is None:
        area = triangle_area(a, b, c)
    a2, b2, c2 = a * a, b * b, c * c
    inv = 1.0 / (8.0 * area)
    return a * (b2 + c2 - a2) * inv, b * (a2 + c2 - b2) * inv, c * (a2 + b2 - c2) * inv


def broadcast_shapes(*shapes) -> torch.Size:
    """``torch.broadcast_shapes`` without its first-call cost (it imports sympy, about a second)."""
    return torch.Size(np.broadcast_shapes(*(tuple(s) for s in shapes)))


def triangle_inequality_margin(a, b, c):
    """``a + b + c - 2 max(a, b, c)``: positive exactly for non-degenerate triangles."""
    return a + b + c - 2.0 * torch.maximum(torch.maximum(a, b), c)

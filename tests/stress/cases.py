"""Generated stress families for ``nric interpolate`` and an independent energy to re-check written frames.

Every case is made in code from :mod:`nric.shapes` (no fixed file), so it can be varied and held-out
variants can be drawn the same way. A case is ``(A, B, F, n_steps, extra CLI flags, cap in seconds)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from nric import shapes
from reference_energy import path_energy_from_positions, shell_energy_from_positions  # noqa: F401


@dataclass
class Case:
    name: str
    A: np.ndarray
    B: np.ndarray
    F: np.ndarray
    n_steps: int
    flags: list = field(default_factory=list)
    cap_s: float = 120.0
    # The outcome the case is held to: "converge", or the reasons a failure may give (fragments of the report's
    # message), for regimes where no minimiser exists or the solver is known to stop at a cap.
    expect: str = "converge"
    fail_reasons: tuple = ()

    def __post_init__(self):
        if (self.expect == "converge") == bool(self.fail_reasons) or self.expect not in ("converge", "fail"):
            raise ValueError(f"{self.name}: expect 'converge' without fail_reasons, or 'fail' with them; got "
                             f"{self.expect!r}, {self.fail_reasons!r}")


def _plate(n=10, stretch=0.0, diagonal="alternate"):
    """The sheet rolled a quarter turn about y (A) and about x (B), B stretched by ``stretch`` across.

    Both rolls are isometric to the flat sheet. With ``diagonal="alternate"`` half the interior vertices have
    valence 4 (degree-4 hinges, as in origami), which makes the sheet a mechanism: with little bending
    stiffness the optimum then lies in a flat valley of nearly isometric flexes.
    """
    V, F = shapes.grid(n, n, diagonal=diagonal)
    B = shapes.roll(V * np.array([1.0, 1.0 + stretch, 1.0]), 0.25, axis=1)
    return shapes.roll(V, 0.25, axis=0), B, F


def _rotation(rng):
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def sliver_case(aspect):
    V, F = shapes.sliver_sheet(12, 12, aspect=aspect, n_slivers=2)
    return Case(f"slivers aspect {aspect:g}", shapes.roll(V, 0.2, axis=1), shapes.roll(V, 0.2, axis=0), F, 4)


def fold_case(degrees, n_steps=4):
    V, F = shapes.grid(10, 6, width=1.0, height=0.6)
    return Case(f"fold to {degrees:g} deg", V, shapes.fold(V, np.deg2rad(degrees), at=0.5), F, n_steps)


def bar_turn_case(turns=1.0, n_steps=8):
    V, F = shapes.closed_bar()
    return Case(f"bar twisted {turns:g} turn", V, shapes.twist(V, 2 * np.pi * turns, axis=2), F, n_steps)


def limb_case(n_around, n_rings, degrees=120.0, n_steps=4, cap_s=600.0):
    V, F = shapes.capsule(n_around, n_rings, radius=0.2, length=3.0)
    B = shapes.bend_limb(V, np.deg2rad(degrees), joint=1.6, width=0.6)
    return Case(f"limb bent {degrees:g} deg ({len(V)} vertices)", V, B, F, n_steps, cap_s=cap_s)


def scale_case(s, scaled_weight):
    A, B, F = _plate()
    flags = ["--bending-weight", repr(1e-3 * s * s)] if scaled_weight else []
    label = "weight x s^2" if scaled_weight else "default weight"
    return Case(f"plate x {s:g}, {label}", A * s, B * s, F, 8, flags)


def ratio_case(ratio, fail_reasons=(), diagonal="regular"):
    A, B, F = _plate(stretch=0.01, diagonal=diagonal)
    label = f"plate{' (valence-4 hinges)' if diagonal == 'alternate' else ''}, bending ratio {ratio:g}"
    return Case(label, A, B, F, 8, ["--bending-ratio", repr(ratio)], expect="fail" if fail_reasons else "converge",
                fail_reasons=tuple(fail_reasons))


def scan_case(n_points, n_steps=4, cap_s=300.0):
    V, F = shapes.scan_patch(n_points)
    return Case(f"scan in mm ({len(V)} vertices)", V, shapes.scan_expression(V), F, n_steps, cap_s=cap_s)


def noise_case(level=0.01):
    V, F = shapes.icosphere(2)
    V = shapes.jitter(V, level, seed=3, F=F)
    return Case(f"sphere with {100 * level:g} % noise", V, shapes.twist(shapes.bend(V, 0.8), 0.6), F, 4)


def components_case():
    V1, F1 = shapes.icosphere(1)
    V2, F2 = shapes.grid(5, 5)
    V = np.concatenate([V1, V2 + np.array([3.0, 0.0, 0.0])])
    F = np.concatenate([F1, F2 + len(V1)])
    B = np.concatenate([V1 * np.array([1.3, 0.8, 1.0]), shapes.roll(V2, 0.2) + np.array([3.0, 0.0, 0.0])])
    return Case("two components", V, B, F, 4)


def torus_case():
    V, F = shapes.torus(20, 10)
    return Case("torus twisted", V, shapes.twist(V, 0.5, axis=0), F, 4)


def rigid_motion_pair(seed=0):
    """The plate pair and the same with B moved by a random rigid motion."""
    A, B, F = _plate()
    rng = np.random.default_rng(seed)
    return A, B, B @ _rotation(rng).T + rng.normal(0, 5, 3), F

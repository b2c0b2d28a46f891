"""What the viewer paints on a sequence of shapes: NRIC values, step energies, changes, integrability.

Every quantity is computed for a whole sequence at once (frames ``0 .. n_frames - 1`` over one set of faces),
so one colour range can hold for all frames (and for a compared second sequence: :func:`common_range`).

==================  ========  ==================================================================================
name                on        value at frame ``k``
==================  ========  ==================================================================================
``dihedrals``       edges     signed dihedral angle (rad)
``lengths``         edges     edge length
``membrane``        faces     membrane energy density of the step ``k - 1 -> k``: ``W_f / A_f`` (``A_f`` the
                              area in frame ``k - 1``, the step's undeformed shape)
``bending``         edges     bending energy of the step ``k - 1 -> k`` on every edge (0 on boundary edges)
``length-strain``   edges     relative length change of the step, ``l_k / l_{k-1} - 1``
``dihedral-change`` edges     dihedral change of the step, ``theta_k - theta_{k-1}`` (rad)
``blend-violation`` vertices  ``max |G_v|`` of the linear NRIC blend ``(1 - t) z_first + t z_last`` at
                              ``t = k / (n_frames - 1)``: how far the NRIC blend the ``linear`` method starts
                              from is from being a mesh (0 on boundary vertices; frames that are meshes have
                              ``|G| ~ 1e-15`` themselves, which is why the blend is shown)
==================  ========  ==================================================================================

Step quantities are 0 on frame 0, which has no previous frame. Energies use the shell energy of the
interpolation (``bending_weight``, ``mu``, ``lam``; the viewer reads them from the folder's ``report.json``);
without a bending weight, the one ``nric interpolate`` would use between the first and the last frame
(:func:`nric.regime.resolve_bending_weight`: the paper's 1e-3 scaled with the squared mesh size).

Colour range (:func:`common_range`): the 1st to 99th percentile of the values of every frame of every sequence
(frame 0 of a step quantity, which is 0 by definition, left out), so a few extreme elements do not squeeze the
rest into one colour; values beyond it are shown in the end colours (saturated).
Nothing here imports polyscope, and numpy only inside the functions (``nric --help`` stays instant).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ENERGIES", "PERCENTILES", "QUANTITIES", "SequenceQuantity", "common_range", "saturated_fraction",
           "sequence_quantity"]

#: name -> (where the values live, colour-bar title)
QUANTITIES = {
    "dihedrals": ("edges", "dihedral angle (rad)"),
    "lengths": ("edges", "edge length"),
    "membrane": ("faces", "membrane energy density of the step"),
    "bending": ("edges", "bending energy of the step"),
    "length-strain": ("edges", "relative length change of the step"),
    "dihedral-change": ("edges", "dihedral change of the step (rad)"),
    "blend-violation": ("vertices", "max |G| of the NRIC blend"),
}
SYMMETRIC = ("dihedrals", "length-strain", "dihedral-change")
STEPS = ("membrane", "bending", "length-strain", "dihedral-change")
ENERGIES = ("membrane", "bending")
#: the colour range runs from the first to the second percentile of all values shown
PERCENTILES = (1.0, 99.0)


@dataclass
class SequenceQuantity:
    """One quantity over all frames of a sequence.

    Attributes
    ----------
    name : str
        A key of :data:`QUANTITIES`.
    defined_on : {'edges', 'faces', 'vertices'}
    values : (n_frames, n_elements) float64 array
        Per-edge values in nric's canonical edge order (the viewer's edge permutation maps them).
    title : str
        Colour-bar title.
    symmetric : bool
        Signed data, shown on a diverging colour map centred at 0.
    bending_weight : float or None
        The bending weight the energy quantities were computed with (None for the others).
    """

    name: str
    defined_on: str
    values: object
    title: str
    symmetric: bool
    bending_weight: float | None = None


def sequence_quantity(name: str, frames, topo, *, bending_weight: float | None = None, mu: float = 1.0,
                      lam: float = 1.0) -> SequenceQuantity:
    """Quantity ``name`` on every frame of a sequence.

    Parameters
    ----------
    name : str
        A key of :data:`QUANTITIES`.
    frames : (n_frames, n_vertices, 3) float array
    topo : Topology
        Of the sequence's faces.
    bending_weight : float, optional
        Bending weight for ``membrane`` and ``bending``; default: the one ``nric interpolate`` resolves for the
        first and last frame (:func:`nric.regime.resolve_bending_weight`).
    mu, lam : float
        Membrane parameters for ``membrane`` and ``bending``.

    Returns
    -------
    SequenceQuantity
    """
    if name not in QUANTITIES:
        raise ValueError(f"quantity: expected one of {tuple(QUANTITIES)}, got {name!r}")
    import numpy as np

    from nric.coords import to_nric

    frames = np.asarray(frames, dtype=np.float64)
    if frames.ndim != 3 or frames.shape[1:] != (topo.n_vertices, 3):
        raise ValueError(f"frames: expected shape (n_frames, {topo.n_vertices}, 3), got {frames.shape}")
    n = topo.n_edges
    z = to_nric(frames, topo)  # (n_frames, 2 * n_edges)
    defined_on, title = QUANTITIES[name]
    if name == "dihedrals":
        values = z[:, n:]
    elif name == "lengths":
        values = z[:, :n]
    elif name == "length-strain":
        values = _steps(z[:, :n], lambda prev, cur: cur / prev - 1.0)
    elif name == "dihedral-change":
        values = _steps(z[:, n:], lambda prev, cur: cur - prev)
    elif name in ENERGIES:
        if bending_weight is None:
            from nric.regime import resolve_bending_weight

            bending_weight, _ = resolve_bending_weight(frames[0], frames[-1], topo.edges)
        values = _step_energies(name, z, topo, bending_weight, mu, lam)
    else:
        values = _blend_violation(z, topo)
    return SequenceQuantity(name, defined_on, np.ascontiguousarray(values, dtype=np.float64), title,
                            name in SYMMETRIC, float(bending_weight) if name in ENERGIES else None)


def _steps(values, step):
    """``step(values[k-1], values[k])`` for ``k >= 1``, zeros on frame 0."""
    import numpy as np

    out = np.zeros_like(values)
    out[1:] = step(values[:-1], values[1:])
    return out


def _step_energies(name, z, topo, bending_weight, mu, lam):
    import numpy as np

    from nric.energies import ShellEnergy, element_energies

    n_elements = topo.n_faces if name == "membrane" else topo.n_edges
    out = np.zeros((len(z), n_elements))
    if len(z) < 2:
        return out
    energy = ShellEnergy(topo, bending_weight=bending_weight, mu=mu, lam=lam)
    parts = element_energies(energy, z[:-1], z[1:])  # all steps at once
    if name == "membrane":
        out[1:] = (parts["membrane"] / parts["area_ref"]).numpy()
    else:
        out[1:] = parts["bending"].numpy()
    return out


def _blend_violation(z, topo):
    import numpy as np
    import torch

    from nric.integrability import Integrability

    out = np.zeros((len(z), topo.n_vertices))
    interior = np.asarray(topo.interior_vertices)
    if len(interior) == 0:
        return out
    t = (np.arange(len(z)) / max(len(z) - 1, 1))[:, None]
    blend = (1.0 - t) * z[0] + t * z[-1]
    with torch.no_grad():
        G = Integrability(topo).values(torch.from_numpy(blend)).numpy()
    out[:, interior] = np.abs(G.reshape(len(z), len(interior), 3)).max(-1)
    return out


def _shown_values(quantities):
    """Every finite value the colours must cover: all frames of all sequences, less frame 0 of step quantities."""
    import numpy as np

    parts = []
    for q in quantities:
        values = q.values[1:] if q.name in STEPS and len(q.values) > 1 else q.values
        parts.append(np.asarray(values, dtype=np.float64).ravel())
    values = np.concatenate(parts)
    return values[np.isfinite(values)]


def common_range(quantities, percentiles=PERCENTILES) -> tuple:
    """``(vmin, vmax)``: one colour range for every frame of every quantity given (all of one name).

    The range runs from the ``percentiles[0]``-th to the ``percentiles[1]``-th percentile of the values (see
    :func:`_shown_values`), so a few extreme elements do not set it; ``(0, 100)`` holds every value. Signed
    quantities get a range symmetric about 0 (the upper percentile of ``|value|``); energies and violations
    start at 0. A range that would be empty (all values equal) is widened so colour maps stay defined.
    """
    import numpy as np

    quantities = list(quantities)
    finite = _shown_values(quantities)
    if finite.size == 0:
        return (0.0, 1.0)
    lo_q, hi_q = percentiles
    if quantities[0].symmetric:
        bound = float(np.percentile(np.abs(finite), hi_q))
        bound = bound if bound > 0 else 1.0
        return (-bound, bound)
    lo, hi = (float(v) for v in np.percentile(finite, [lo_q, hi_q]))
    if quantities[0].name in (*ENERGIES, "blend-violation"):
        lo = min(lo, 0.0)
    if hi <= lo:
        hi = lo + max(abs(lo), 1.0) * 1e-6
    return (lo, hi)


def saturated_fraction(quantities, vminmax) -> float:
    """The fraction of the values of :func:`common_range` that lie outside ``vminmax`` (shown saturated)."""
    finite = _shown_values(list(quantities))
    if finite.size == 0:
        return 0.0
    lo, hi = vminmax
    return float(((finite < lo) | (finite > hi)).mean())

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
interpolation (``bending_weight``, ``mu``, ``lam``; the viewer reads them from the folder's ``report.json``).
Nothing here imports polyscope, and numpy only inside the functions (``nric --help`` stays instant).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["QUANTITIES", "SequenceQuantity", "common_range", "sequence_quantity"]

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
    """

    name: str
    defined_on: str
    values: object
    title: str
    symmetric: bool


def sequence_quantity(name: str, frames, topo, *, bending_weight: float = 1e-3, mu: float = 1.0,
                      lam: float = 1.0) -> SequenceQuantity:
    """Quantity ``name`` on every frame of a sequence.

    Parameters
    ----------
    name : str
        A key of :data:`QUANTITIES`.
    frames : (n_frames, n_vertices, 3) float array
    topo : Topology
        Of the sequence's faces.
    bending_weight, mu, lam : float
        Shell energy parameters for ``membrane`` and ``bending``.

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
    elif name in ("membrane", "bending"):
        values = _step_energies(name, z, topo, bending_weight, mu, lam)
    else:
        values = _blend_violation(z, topo)
    return SequenceQuantity(name, defined_on, np.ascontiguousarray(values, dtype=np.float64), title,
                            name in SYMMETRIC)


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


def common_range(quantities) -> tuple:
    """``(vmin, vmax)`` holding every value of every quantity given (all of one name).

    Signed quantities get a range symmetric about 0; energies and violations start at 0. A range that
    would be empty (all values equal) is widened so colour maps stay defined.
    """
    import numpy as np

    quantities = list(quantities)
    values = np.concatenate([q.values.ravel() for q in quantities])
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return (0.0, 1.0)
    if quantities[0].symmetric:
        bound = float(np.abs(finite).max())
        bound = bound if bound > 0 else 1.0
        return (-bound, bound)
    lo, hi = float(finite.min()), float(finite.max())
    if quantities[0].name in ("membrane", "bending", "blend-violation"):
        lo = min(lo, 0.0)
    if hi <= lo:
        hi = lo + max(abs(lo), 1.0) * 1e-6
    return (lo, hi)

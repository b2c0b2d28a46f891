"""Per-element parts of the discrete shell energy: one membrane value per face, one bending value per edge.

:meth:`ShellEnergy.value <nric.energies.ShellEnergy.value>` sums element terms; :func:`element_energies` returns
those terms before the sum, so a viewer can paint where a deformation costs energy. The closed forms are the
ones the energy itself uses (:func:`~.membrane.membrane_face_terms`, :func:`~.bending.bending_hinge_terms`),
evaluated on the same face and hinge data, so the element values add up to :meth:`ShellEnergy.terms` to
roundoff.
"""

from __future__ import annotations

import torch

from ..errors import InadmissibleNRICError
from .bending import bending_hinge_terms, hinge_weight_terms
from .membrane import membrane_face_terms
from .shell import ShellEnergy, _Accumulator

__all__ = ["element_energies"]


def element_energies(energy: ShellEnergy, z_ref, z_def, *, check: bool = True) -> dict:
    """Membrane energy of every face and bending energy of every edge of ``W[z_ref, z_def]``.

    Parameters
    ----------
    energy : ShellEnergy
        Supplies the topology and the weights (``membrane_weight``, ``bending_weight``, ``mu``, ``lam``).
    z_ref, z_def : (..., 2 * n_edges) float array or tensor
        Undeformed and deformed NRIC, broadcastable batch dimensions (as for :meth:`ShellEnergy.value`).
    check : bool
        Raise :class:`~nric.errors.InadmissibleNRICError` on inadmissible input (default). With ``False``
        the element values of an inadmissible entry are whatever the closed forms give there (NaN or inf on
        the offending elements).

    Returns
    -------
    dict
        ``'membrane'``: ``(..., n_faces)`` tensor, ``membrane_weight * W_f`` of every face;
        ``'bending'``: ``(..., n_edges)`` tensor, ``bending_weight * W_e`` of every edge (0 on boundary edges);
        ``'area_ref'``: ``(..., n_faces)`` tensor, the undeformed face areas (``membrane / area_ref`` is the
        membrane energy density). ``membrane.sum(-1)`` and ``bending.sum(-1)`` equal
        ``energy.terms(z_ref, z_def)['membrane']`` and ``['bending']``. Not differentiable (computed under
        ``torch.no_grad``).

    Raises
    ------
    TypeError
        ``energy`` is not a :class:`ShellEnergy`.
    InadmissibleNRICError
        With ``check=True``, for inadmissible input (see :mod:`nric.energies.shell`).
    """
    if not isinstance(energy, ShellEnergy):
        raise TypeError(f"energy: expected a nric.energies.ShellEnergy, got {type(energy).__name__}")
    z_ref, z_def = energy._prepare(z_ref, z_def)
    with torch.no_grad():
        acc = _Accumulator.start(energy, z_ref, z_def, 0, ())
        bad = acc.bad
        membrane = torch.zeros_like(acc.area_ref)
        if energy.membrane_weight != 0.0:
            eta = energy.membrane_weight
            membrane = membrane_face_terms(acc.x_ref, acc.x_def, acc.area_ref, acc.area_def, eta * energy.mu,
                                           eta * energy.lam).value
        bending = acc.z_ref.new_zeros(acc.z_ref.shape[:-1] + (energy.n_edges,))
        if energy.bending_weight != 0.0:
            hidx = energy._hinge_index(acc.z_ref.device)
            theta_ref = acc.z_ref.index_select(-1, hidx["dihedral"])
            theta_def = acc.z_def.index_select(-1, hidx["dihedral"])
            bad = bad | ~torch.isfinite(theta_ref).all(-1) | ~torch.isfinite(theta_def).all(-1)
            weights = hinge_weight_terms(*acc.hinge_data(), 0)
            per_hinge = bending_hinge_terms(weights, theta_ref, theta_def, energy.bending_weight).value
            bending = bending.index_copy(-1, hidx["interior"], per_hinge)
        if check and bool(bad.any()):
            raise InadmissibleNRICError(energy._diagnose(z_ref, z_def))
    return {"membrane": membrane, "bending": bending, "area_ref": acc.area_ref}

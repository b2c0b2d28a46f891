"""Deformation energies ``W[z_ref, z_def]`` on NRIC (first argument undeformed; weights from it).

Energies (all share the :class:`NRICEnergy` interface: batched ``value`` with autograd, ``derivatives``,
``gradient``, ``hessian``, cached sparse Hessian patterns)
-------------------------------------------------------------------------------------------------------
ShellEnergy        membrane + bending discrete shell energy (NRIC.md §5.1-5.3)
QuadraticEnergy    weighted squared NRIC differences, a cheap warm-start energy (NRIC.md §5.4)
shell_energy       one-shot functional form of ShellEnergy (numpy or torch input)
NodalShellEnergy   the same shell energy as a function of vertex positions (the nodal baseline)
nodal_shell_energy one-shot functional form of NodalShellEnergy

Pieces
------
element_energies   membrane energy of every face and bending energy of every edge (for pictures)
EnergyDerivatives  value, gradients and Hessian triplets of a batch of pairs
HESSIAN_BLOCKS     ``('ref_ref', 'ref_def', 'def_def')``
membrane_face_terms, bending_hinge_terms, hinge_weight_terms, hinge_edges
                   per-face / per-hinge closed forms shared by autograd and sparse assembly
"""

from .bending import bending_hinge_terms, hinge_edges, hinge_weight_terms
from .elements import element_energies
from .membrane import membrane_face_terms
from .nodal import NodalEnergy, NodalShellEnergy, nodal_shell_energy
from .quadratic import QuadraticEnergy
from .shell import DEGENERATE_AREA_RATIO, HESSIAN_BLOCKS, EnergyDerivatives, NRICEnergy, ShellEnergy, shell_energy

__all__ = [
    "ShellEnergy",
    "QuadraticEnergy",
    "NodalEnergy",
    "NodalShellEnergy",
    "nodal_shell_energy",
    "shell_energy",
    "NRICEnergy",
    "EnergyDerivatives",
    "HESSIAN_BLOCKS",
    "DEGENERATE_AREA_RATIO",
    "element_energies",
    "membrane_face_terms",
    "bending_hinge_terms",
    "hinge_weight_terms",
    "hinge_edges",
]

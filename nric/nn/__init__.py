"""PyTorch modules: NRIC inside ``torch.nn`` pipelines (encoders, decoders, energies, learnable shapes, geodesics).

Modules (all batched over leading dimensions; float64 by default, float32 accepted and kept)
-------------------------------------------------------------------------------------------
NRICMap              ``V (..., n_vertices, 3) -> z (..., 2E)``; closed-form backward and jvp, ``torch.func``-ready
NRICDecoder          ``z (..., 2E) -> V (..., n_vertices, 3)``: least squares over all lengths and angles (no
                     spanning tree; implicit-function backward), frames integration (fast, exact if integrable),
                     or ``"auto"``; one documented rigid placement for all
ShellEnergyModule    ``W[z_ref, z_def]`` (membrane + bending), optional asynchronous admissibility check
IntegrabilityModule  ``G(z)``: the quaternion integrability residuals
NRICShape            learnable NRIC of one mesh or a batch; admissible by construction (every triangle valid for
                     any parameter value) and a learnable rigid placement (``placement=False``: the seed face
                     stays as in V); ``forward()`` gives positions, ``integrability()`` the residuals
DiscreteGeodesic     learnable inner shapes of a path (or a batch of paths); ``solve()`` runs KKT-Newton in place
GeodesicPath         :func:`geodesic_path` as a module (``nn.Sequential``-friendly: input ``(..., 2, n_vertices, 3)``)
ElasticMean          :func:`elastic_mean` as a module

Functions
---------
geodesic_path        NRIC ``(..., K + 1, 2E)`` of the time-discrete geodesic between A and B, differentiable in A,
                     B and the energy parameters by implicit differentiation of the KKT conditions
extrapolate          the discrete exponential map (geodesic shooting from two shapes), differentiable in both by
                     the implicit function theorem on each step
elastic_mean         NRIC of the elastic mean ``argmin sum_i w_i W[z_i, z]`` of inputs (positions or NRIC),
                     differentiable in the inputs, the weights and the energy parameters (one KKT solve backward)
admissible_lengths   the smooth map from unconstrained parameters to valid edge lengths (with ``length_box``,
                     ``length_parameters``)

Bending weight: ``bending_weight=None`` (the default of ``geodesic_path``, ``GeodesicPath``, ``DiscreteGeodesic``
and ``ShellEnergyModule``) is :func:`nric.interpolate`'s, resolved by :func:`nric.regime.resolve_bending_weight`
from the end shapes (``ShellEnergyModule``: from its ``reference=`` shape or pair, an error without one);
``bending_ratio=`` gives it in scale-free form.

Implementation modules: :mod:`.modules`, :mod:`.decoder`, :mod:`.geodesic`, :mod:`.admissible` and
:mod:`.calculus` (extrapolation), :mod:`.mean` and
:mod:`.implicit` (implicit differentiation of stationary points to any order, shared by the least-squares
decoder and the geodesic).

Device and dtype: the closed-form pieces (map, energies, integrability, frames decoding, ``NRICShape``) run on
any device without host synchronisation. The least-squares decoder and the geodesic call scipy's sparse
factorisations: they compute on the CPU in float64 and copy the result back (differentiably).
"""

from .admissible import admissible_lengths, length_box, length_parameters
from .calculus import extrapolate
from .decoder import NRICDecoder
from .geodesic import GeodesicPath, geodesic_path
from .mean import ElasticMean, elastic_mean
from .modules import DiscreteGeodesic, IntegrabilityModule, NRICMap, NRICShape, ShellEnergyModule

__all__ = [
    "NRICMap",
    "NRICDecoder",
    "ShellEnergyModule",
    "IntegrabilityModule",
    "NRICShape",
    "DiscreteGeodesic",
    "GeodesicPath",
    "geodesic_path",
    "extrapolate",
    "ElasticMean",
    "elastic_mean",
    "admissible_lengths",
    "length_box",
    "length_parameters",
]

"""nric: shape interpolation and time-discrete geodesics of triangle meshes in NRIC.

The main verbs are attributes of the package, imported on first use (``import nric`` itself stays cheap: no
torch, no scipy.sparse until a verb needs them):

Meshes
    :func:`load_mesh`, :func:`load_meshes`, :func:`save_mesh`, :func:`validate_mesh`, :func:`mesh_quality`,
    :class:`Topology`
NRIC and back
    :func:`to_nric`, :func:`nric_map`, :func:`integrability`, :class:`Integrability`, :func:`reconstruct`
Energies
    :func:`shell_energy`, :class:`ShellEnergy`
Interpolation
    :func:`interpolate` (returns an :class:`InterpolationResult`), :func:`path_energy`, :func:`bending_ratio`
Shape spaces
    :class:`ShapeSpace` (one per connectivity: topology, energies, constraints and solver set-up reused across
    calls; ``ShapeSpace(F).interpolate(A, B, n_steps)``)
Extrapolation and means
    ``ShapeSpace.extrapolate`` / ``ShapeSpace.log`` (the discrete exponential map and its inverse, an
    :class:`ExtrapolationResult`; :mod:`nric.calculus`), ``ShapeSpace.mean`` / :func:`elastic_mean` (the elastic
    mean, a :class:`MeanResult`; :mod:`nric.mean`)
Transport and resampling
    ``ShapeSpace.transport`` (pole ladder, a :class:`TransportResult`), ``ShapeSpace.transfer`` (the analogy
    ``A : B = C : D``, a :class:`TransferResult`), ``ShapeSpace.resample`` (many frames from a solved path, a
    :class:`ResampleResult`); the modules :mod:`nric.transport` and :mod:`nric.resample` hold the functions
Errors and warnings
    the classes of :mod:`nric.errors`
"""
from .errors import *  # noqa: F401,F403
from .topology import Topology, DualTree, check_same_connectivity  # noqa: F401

_LAZY = {
    "load_mesh": "io", "load_meshes": "io", "save_mesh": "io", "validate_mesh": "io", "mesh_quality": "io",
    "to_nric": "coords", "nric_map": "coords",
    "integrability": "integrability", "Integrability": "integrability",
    "reconstruct": "reconstruct",
    "shell_energy": "energies", "ShellEnergy": "energies",
    "interpolate": "geodesic", "InterpolationResult": "geodesic", "path_energy": "geodesic",
    "bending_ratio": "regime",
    "ShapeSpace": "space",
    "elastic_mean": "mean", "MeanResult": "mean",
    "ExtrapolationResult": "calculus",
    "TransportResult": "transport", "TransferResult": "transport", "ResampleResult": "resample",
}


def __getattr__(name):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'nric' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__():
    return sorted(list(globals()) + list(_LAZY))

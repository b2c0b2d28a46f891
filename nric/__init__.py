"""nric: shape interpolation and time-discrete geodesics of triangle meshes in NRIC."""
from .errors import *  # noqa: F401,F403
from .topology import Topology, DualTree, check_same_connectivity  # noqa: F401

"""Non-learned controllers to compare against: desired velocity, ORCA and NH-ORCA."""

from rvojax.baselines.desired import DesiredVelocityController
from rvojax.baselines.nh_orca import NHOrcaController
from rvojax.baselines.orca import OrcaController, OrcaParams, orca_velocities

__all__ = [
    "DesiredVelocityController",
    "NHOrcaController",
    "OrcaController",
    "OrcaParams",
    "orca_velocities",
]

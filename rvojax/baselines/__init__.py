"""Non-learned controllers to compare against: desired velocity, ORCA and NH-ORCA."""

from rvojax.baselines.desired import DesiredVelocityController

__all__ = ["DesiredVelocityController"]

"""fusion: remote calibration and trajectory replanning of robot manipulators.

Estimates the base error ``T_planned_actual`` (the paper's T_bb1) from a
calibration grid seen by several sensors, and replans trajectories so the arm
follows the path planned in the world. SI units; ``T_A_B`` maps B into A.
"""

from fusion.errors import FusionError

__all__ = ["FusionError"]
__version__ = "0.1.0"

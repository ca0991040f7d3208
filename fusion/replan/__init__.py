"""Trajectory replanning for a misplaced robot base (paper §4 and §5).

- :mod:`fusion.replan.trajectories`: planned trajectories in the planned frame (the
  paper's §6 circle, joint-space plans mapped through FK, CSV files).
- :mod:`fusion.replan.cartesian`: §4 position replanning, eq. (20)-(23).
- :mod:`fusion.replan.control`: §5.3 pose control with a known base error,
  eq. (38)-(42), and with the velocity-space calibration signal, eq. (43)-(44).
- :mod:`fusion.replan.simulation`: the kinematic simulation loop, the reachability and
  joint-limit checks, and the :class:`~fusion.replan.simulation.ReplanRun` result.
- :mod:`fusion.replan.control_space`, :mod:`fusion.estimators.velocity_space`: §5.1 path
  planning and the §5.2 velocity-space calibration.
- :mod:`fusion.replan.blend`: the hand-off from the online EKF: a schedule of estimates
  blended into the §4 / §5.3 laws during a run, with a bound on the joint-rate step.
"""

from enum import StrEnum


class Method(StrEnum):
    """How the base error enters the controller."""

    position = "position"  # paper §4, eq. (20)-(23)
    pose = "pose"  # §5.3 with the known T, eq. (38)-(42)
    velocity_space = "velocity-space"  # §5.2 calibration signal T_c(t) into §5.3, eq. (43)-(44)


__all__ = ["Method"]

"""Estimators of the base error ``T_planned_actual``; all consume the same sensor models
and return an :class:`Estimate`.

- :func:`fusion.estimators.newton.newton` — the paper's Newton baseline (§3.1, eq. 4-6).
- :func:`fusion.estimators.closed_form.closed_form` — weighted Horn/Umeyama on point pairs,
  the global initializer of the others.
- :func:`fusion.estimators.graph.graph` — the GTSAM factor graph (maximum likelihood,
  robust losses, covariance from the graph's information at the estimate; unknowns beyond
  the base in :mod:`fusion.estimators.joint`).
- :func:`fusion.estimators.reference_graph.reference_graph` — the same estimator written
  one GTSAM factor per reading: slow, obviously right, the graph's reference in the tests.
- :func:`fusion.estimators.ekf.ekf` — the EKF front-end (filterpy), one update per reading.

The functions are not re-exported here: each shares its module's name.
"""

from fusion.estimators.base import Estimate

__all__ = ["Estimate"]

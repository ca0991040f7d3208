"""Whether to act on a calibration: "use", "check" or "not determined", decided here only.

An estimate is only as good as what the readings can say about it. The verdict is

- **not determined** when the readings cannot say how good the estimate is: a sensor's
  noise is estimated from the residuals but the readings leave it no redundancy (as many
  residual rows as parameters they determine), and it carries more than 1 % of a base
  parameter's variance: that bound is unknown. The verdict gives the number of poses to
  add. (One that carries less leaves only its own unknowns' bounds open: a note says so.)
- **check** when something says the answer may be wrong: the estimator did not converge;
  a sensor's two-sided chi-square test fails (residuals larger than its stated noise
  allows: the noise is understated or the model is wrong; or smaller: the noise is
  overstated by about ``1 / sqrt(chi2_ratio)``x, so the intervals are that much too wide)
  (:func:`fusion.estimators.identifiability.adequacy`, degrees of freedom = rows less the
  sensor's leverage); a noise, stated or estimated, outside its plausible range (the
  command line's ``--expected-noise``, else the set's ``expected_noise``, else its sensor
  kind's: :func:`fusion.sensors.plausible.plausible_range`; the likely causes named in
  order: wrong robot model, wrong units, readings taken while moving, wrong tip frame);
  the base or a tool target out of the scene (a base further than :data:`SCENE_FACTOR`
  times the scene's size from the planned origin, a target further than
  :data:`REACH_FACTOR` times the arm's reach from the flange: a unit error); parameters
  the readings cannot determine; and, in a report, estimators or sensor subsets that
  disagree beyond 3 sigma;
- **use** otherwise. With little redundancy the noise estimate itself is uncertain: the
  3-sigma intervals are then widened by the Student-t factor ``t_nu(Phi(3)) / 3``, ``nu``
  the Welch-Satterthwaite effective degrees of freedom of each parameter's variance over
  the estimated noises' shares of it (:func:`fusion.estimators.joint._intervals`), and a
  note says so and how many poses would bring them within 10 % of the known-noise ones.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fusion.estimators.identifiability import MIN_TEST_DOF, redundancy_for
from fusion.estimators.joint import NEGLIGIBLE_SHARE
from fusion.estimators.registry import ESTIMATORS
from fusion.format.records import CalibrationSet
from fusion.format.sensor_types import TRACKER_TYPES
from fusion.robot import Robot
from fusion.sensors.plausible import FROM_COMMAND_LINE, plausible_range, stated_noise

USE, CHECK, NOT_DETERMINED = "use", "check", "not determined"
#: What each verdict requires, as the report's help text says it.
VERDICT_RULES = (
    (
        USE,
        "every sensor's noise is determined (stated, or estimated with redundancy left); "
        "every stated noise passes its two-sided chi-square test at 1 % (degrees of "
        "freedom: its rows less its leverage); every noise lies in its sensor kind's "
        "plausible range (or the set's expected_noise, or --expected-noise's); the base "
        "and targets lie in the scene; every parameter is identifiable; the estimator "
        "converged; other estimators and sensor subsets agree within 3 sigma. The 3-sigma "
        "bounds are widened by the Student-t factor where a noise is estimated from few "
        "degrees of freedom.",
    ),
    (
        CHECK,
        "any of those tests failed: the reasons name it and the likely causes (a wrong "
        "robot model, wrong units, readings taken while moving, a wrong tip frame; a "
        "noise overstated by about N x).",
    ),
    (
        NOT_DETERMINED,
        "an estimated noise has no redundancy (as many residual rows as parameters the "
        "readings determine) and carries more than 1 % of the base's variance: no "
        "interval can be given; the reasons say how many poses to add.",
    ),
)
#: Widening beyond this is said (the factor applies all the same)...
WIDENING_SAID = 1.05
#: ...and beyond this, with the poses that would bring it back.
WIDENING_NOTED = 1.1
#: A base further from the planned origin than this many times the scene's size.
SCENE_FACTOR = 10.0
#: Residual rows a pose adds to each estimated noise group (a pose tracker's rotation and
#: position are two groups of 3).
ROWS_PER_GROUP = 3
#: The scene is at least this large [m] (a set may place everything at its origin).
MIN_SCENE = 1.0
#: A tool target further from the flange than this many times the arm's reach.
REACH_FACTOR = 2.0
#: The likely causes of an implausible noise or a failed fit, most likely first.
CAUSES = (
    "a wrong robot model (the set's robot.urdf, import --robot)",
    "wrong units (import --length-unit / --angle-unit; a set is in m and rad)",
    "readings taken while the arm moved (import --max-joint-speed)",
    "a wrong tip frame (robot.tip_frame, import --tip)",
)


@dataclass(frozen=True)
class Verdict:
    """The decision and why: ``reasons`` make it (none for "use"), ``notes`` are said
    beside it; ``interval_factor`` multiplies the 3-sigma bounds (inf: not determined)."""

    status: str
    reasons: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()
    interval_factor: float = 1.0
    undetermined: tuple[str, ...] = field(default=(), repr=False)

    def to_dict(self) -> dict[str, Any]:
        factor = self.interval_factor
        return {
            "status": self.status,
            "reasons": list(self.reasons),
            "notes": list(self.notes),
            "interval_factor": factor if math.isfinite(factor) else None,
        }


def decide(
    undetermined: Sequence[str], check: Sequence[str], notes: Sequence[str] = (), factor=1.0
) -> Verdict:
    """The verdict of the reasons found: any that leaves the answer undetermined wins,
    then any that asks for a check."""
    if undetermined:
        status = NOT_DETERMINED
    elif check:
        status = CHECK
    else:
        status = USE
    return Verdict(
        status, (*undetermined, *check), tuple(notes), factor, undetermined=tuple(undetermined)
    )


def combined(verdict: Verdict, more_checks: Sequence[str]) -> Verdict:
    """The verdict with further reasons to check (a report's disagreements)."""
    return decide(
        verdict.undetermined,
        [r for r in verdict.reasons if r not in verdict.undetermined] + list(more_checks),
        verdict.notes,
        verdict.interval_factor,
    )


def assess(
    estimate,
    cs: CalibrationSet,
    robot: Robot,
    *,
    expected_noise: Mapping[str, tuple[float, float]] | None = None,
) -> Verdict:
    """The verdict on one estimate of a set (module docstring), before any comparison
    with other estimators.

    Args:
        estimate: an :class:`~fusion.estimators.base.Estimate` with its diagnostics
            (``adequacy``, and from the joint graph ``noise`` and ``identifiability``).
        cs: the set it was computed from; robot: its robot.
        expected_noise: ``--expected-noise`` ranges by ``SENSOR`` or ``SENSOR.QUANTITY``;
            where one gives a range for a noise quantity, it overrides the set's
            ``expected_noise`` (:attr:`CalibrationSet.expected_noise`), which overrides the
            sensor kind's.
    """
    undetermined, check, notes = [], [], []
    diagnostics = estimate.diagnostics
    noise = diagnostics.get("noise") or {}
    factor = _redundancy(noise, diagnostics.get("intervals") or {}, cs, undetermined, notes)
    if not estimate.converged:
        check.append(f"{estimate.estimator} did not converge")
    causes = _causes(cs, diagnostics.get("unknowns") or ["base"])
    adequacy = diagnostics.get("adequacy") or {}
    check += _untested_reasons(estimate.estimator, adequacy)
    check += _adequacy_reasons(adequacy, causes)
    check += _noise_reasons(noise, cs, expected_noise, causes)
    check += _scene_reasons(estimate, cs, robot)
    identifiability = diagnostics.get("identifiability") or {}
    if identifiability.get("unobservable") or identifiability.get("weak"):
        check.append(
            "some parameters are not identifiable (the identifiability report names them): "
            "their values come from the priors"
        )
    return decide(undetermined, check, notes, factor)


def _redundancy(
    noise: Mapping, intervals: Mapping, cs: CalibrationSet, undetermined: list, notes: list
) -> float:
    """The base's interval factor (:func:`fusion.estimators.joint._intervals`): an
    estimated noise without redundancy that carries the base -> undetermined, with the
    poses to add; one that does not -> a note; few dof -> the widening and a note."""
    shares = intervals.get("shares", {})
    for sensor, entry in noise.items():
        if not entry.get("estimated") or entry.get("determined", True):
            continue
        r, share = float(entry.get("redundancy", 0.0)), shares.get(sensor, 1.0)
        more = max(1, math.ceil((1.0 - r) / ROWS_PER_GROUP))
        what = (
            f"the noise of {sensor} cannot be estimated: its readings leave no redundancy "
            f"(r = {r:.2f}; as many residual rows as parameters they determine)"
        )
        if share > NEGLIGIBLE_SHARE:
            undetermined.append(
                f"{what}, and it carries {100 * share:.0f} % of the base's variance, so no "
                f"interval can be given; record at least {more} more "
                f"pose{'s' if more > 1 else ''} ({_rows_per_pose(cs, sensor)} rows each), or "
                "state the sensor's sigma"
            )
        else:
            notes.append(
                f"{what}; it carries under {100 * NEGLIGIBLE_SHARE:.0f} % of the base's "
                "variance, so the base's bounds hold without it (its own unknowns' do not)"
            )
    base = intervals.get("quantities", {}).get("base")
    if base is None:
        return 1.0
    factor, dof = base["factor"], base["dof"]
    if math.isfinite(factor) and factor > WIDENING_SAID:
        more = max(0, math.ceil((redundancy_for(WIDENING_NOTED) - dof) / ROWS_PER_GROUP))
        estimated = [s for s, e in noise.items() if e.get("estimated")]
        notes.append(
            f"the 3-sigma bounds are widened x{factor:.2f} (Student-t on {dof:.1f} effective "
            f"degrees of freedom): the noise of {', '.join(estimated)} is estimated from "
            "the residuals"
            + (
                f"; about {more} more poses bring them within 10 % of the known-noise ones"
                if factor > WIDENING_NOTED
                else ""
            )
        )
    return factor


def _rows_per_pose(cs: CalibrationSet, sensor: str) -> int:
    return 6 if cs.sensors[sensor].type == "pose-tracker" else 3


def _causes(cs: CalibrationSet, unknowns: Sequence[str]) -> tuple[str, ...]:
    """:data:`CAUSES`, after a tool target taken as stated where trackers read one."""
    trackers = [s for s, spec in cs.sensors.items() if spec.type in TRACKER_TYPES]
    if trackers and not any(u.startswith("target") for u in unknowns):
        return (
            "a tool target not where the set states it (estimate it: --unknowns base,target)",
            *CAUSES,
        )
    return CAUSES


def _untested_reasons(estimator: str, adequacy: Mapping[str, Mapping]) -> list[str]:
    """Where no stated noise could test the model: say why (the tool cannot know)."""
    stated = {s: t for s, t in adequacy.items() if not t.get("noise_estimated")}
    if not stated or any(t.get("tested", True) for t in stated.values()):
        return []
    entry = ESTIMATORS.get(estimator)
    if entry is not None and not entry.weighted:
        return [
            f"{estimator} does not weigh the readings by their noise, so its residuals "
            "cannot test the model (--estimator graph does)"
        ]
    return [
        "no sensor's fit can be tested: the readings leave no redundancy (as many residual "
        "rows as parameters they determine); record more poses"
    ]


def _adequacy_reasons(adequacy: Mapping[str, Mapping], causes: Sequence[str]) -> list[str]:
    reasons = []
    for sensor, test in adequacy.items():
        finding, ratio = test.get("finding"), test.get("chi2_ratio")
        if finding == "too large" or (finding is None and not test.get("consistent", True)):
            if test.get("dof", 0.0) >= MIN_TEST_DOF:
                how = (
                    f"{_times(test)} its stated noise (chi2/dof {ratio:.3g} on "
                    f"{test['dof']:.1f} dof)"
                )
            else:
                how = (
                    f"far beyond its stated noise (chi2 {test['chi2']:.3g} where a right model "
                    "leaves almost nothing: no redundancy)"
                )
            reasons.append(
                f"the model does not explain {sensor}: its residuals are {how}; the noise is "
                "understated, or: " + "; ".join(causes)
            )
        elif finding == "too small":
            reasons.append(
                f"the noise of {sensor} is overstated by about {1 / test['noise_factor']:.3g}x "
                f"(chi2/dof {ratio:.3g} on {test['dof']:.1f} dof): its residuals are far "
                "smaller than its stated sigma, so every interval is that much too wide"
            )
    return reasons


def _times(test: Mapping) -> str:
    factor = test.get("noise_factor")
    return f"{factor:.3g}x" if factor else "larger than"


def _noise_reasons(
    noise: Mapping,
    cs: CalibrationSet,
    expected: Mapping[str, tuple[float, float]] | None,
    causes: Sequence[str],
) -> list[str]:
    """Each noise, stated or estimated, outside its range: the command line's
    (``expected``), else the set's ``expected_noise``, else its kind's; the reason names
    which."""
    reasons = []
    for sensor, spec in cs.sensors.items():
        values = {q: (v, False) for q, v in stated_noise(spec).items()}
        entry = noise.get(sensor) or {}
        if entry.get("estimated") and entry.get("determined", True):
            values |= {
                q: (float(entry[q]), True)
                for q in ("sigma", "sigma_position", "sigma_rotation")
                if q in entry
            }
        for quantity, (value, estimated) in values.items():
            bounds = plausible_range(
                sensor, spec.type, quantity, expected, in_set=cs.expected_noise
            )
            if bounds is None or bounds.admits(value):
                continue
            how = "estimated" if estimated else "stated"
            side = "above" if value > bounds.high else "below"
            reasons.append(
                f"{sensor}'s {how} {quantity} {value:.3g} {bounds.unit} is {side} "
                f"{bounds.source} {bounds.low:.3g}..{bounds.high:.3g} {bounds.unit}: likely "
                + "; or ".join(causes if side == "above" else CAUSES[1:2])
                + (
                    " (--expected-noise overrides the range)"
                    if bounds.source != FROM_COMMAND_LINE
                    else ""
                )
            )
    return reasons


def _scene_reasons(estimate, cs: CalibrationSet, robot: Robot) -> list[str]:
    """A base or a target far outside the scene: a unit error, not a misplacement."""
    reach = _reach(cs, robot)
    scene = max(reach, _scene_size(cs), MIN_SCENE)
    reasons = []
    distance = float(np.linalg.norm(estimate.T_planned_actual.translation()))
    if distance > SCENE_FACTOR * scene:
        reasons.append(
            f"the base lies {distance:.4g} m from the planned origin, {distance / scene:.3g}x "
            f"the scene's {scene:.3g} m (the sensors' placements, the grid, the arm's reach): a "
            "unit "
            "error, not a misplacement — check the import's --length-unit and "
            "--angle-unit (a set is in m and rad)"
        )
    for name, unknown in (estimate.unknowns or {}).items():
        if not name.startswith("target:"):
            continue
        value = unknown.value
        offset = value.translation() if hasattr(value, "translation") else value
        length = float(np.linalg.norm(offset))
        if reach > 0 and length > REACH_FACTOR * reach:
            reasons.append(
                f"{name} lies {length:.4g} m from the flange, {length / reach:.3g}x the arm's "
                f"reach of {reach:.3g} m: a unit error or a wrong tip frame"
            )
    return reasons


def _reach(cs: CalibrationSet, robot: Robot) -> float:
    """The largest tip distance from the base over the readings' joints [m]."""
    joints = [r.joints for r in cs.measurements if getattr(r, "joints", None) is not None]
    if not joints:
        return 0.0
    sample = joints[:: max(1, len(joints) // 50)]
    return max(float(np.linalg.norm(robot.p_actual_tip(np.asarray(q)))) for q in sample)


def _scene_size(cs: CalibrationSet) -> float:
    """The largest distance of a grid point or a sensor's stated placement from its
    frame's origin [m] (not the readings': in a wrong unit they would scale the scene
    with them)."""
    sizes = [float(np.linalg.norm(p.position)) for p in cs.grid]
    for spec in cs.sensors.values():
        for name in ("T_planned_tracker", "T_planned_laser", "T_actual_camera"):
            placement = getattr(spec, name, None)
            if placement is not None:
                sizes.append(float(np.linalg.norm(placement.position)))
    return max(sizes, default=0.0)

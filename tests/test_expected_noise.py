"""A set's ``sensors.<name>.expected_noise`` (format version 2) in the verdict, and the
command line's ``--expected-noise`` over it (fusion.estimators.verdict,
fusion.sensors.plausible).

The set is the shipped ``datasets/ur5-tracker.json``: a point tracker whose stated sigma
(5e-5 m) is the noise its readings were simulated with, and whose truth is known. The
format side (reading, writing, errors) is in tests/test_io.py.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fusion.cli import main
from fusion.data import datasets_dir
from fusion.format import calibration_set_from_dict, read_calibration_set
from fusion.format.records import EXPECTED_FACTOR
from fusion.format.sensor_types import NOISE_QUANTITIES
from fusion.sensors import plausible
from fusion.sensors.plausible import PLAUSIBLE_NOISE, parse_expected_noise, plausible_range
from fusion.tools.calibrate import estimate_set

SET = datasets_dir() / "ur5-tracker.json"
TRUE_SIGMA = 5e-5  # m: the tracker's noise the readings were drawn with (and stated)
UNKNOWNS = ("base", "target")


def tracker_set(expected_noise=None, *, stated: bool = True):
    """ur5-tracker, its tracker with ``expected_noise`` in the file (None: none), its
    sigma stated or withheld (then estimated from the residuals)."""
    doc = json.loads(SET.read_text())
    tracker = doc["sensors"]["tracker"]
    if expected_noise is not None:
        tracker["expected_noise"] = expected_noise
    if not stated:
        del tracker["sigma"]
    return calibration_set_from_dict(doc, file=SET, base_dir=SET.parent)


def verdict(cs, *cli: str) -> dict:
    estimate = estimate_set(cs, unknowns=UNKNOWNS, expected_noise=parse_expected_noise(cli))
    return estimate.diagnostics["verdict"]


def position_error(cs, estimate) -> float:
    return float(np.linalg.norm(cs.truth.pose3().between(estimate.T_planned_actual).translation()))


def test_the_quantities_are_the_plausible_ranges_and_the_factor_is_one():
    assert {t: tuple(q) for t, q in PLAUSIBLE_NOISE.items()} == NOISE_QUANTITIES
    assert plausible.EXPECTED_FACTOR is EXPECTED_FACTOR == 3.0


def test_the_sets_expected_noise_asks_for_a_check_and_the_command_line_overrides_it():
    """Expected 1 mm: the stated 0.05 mm is below 0.33..3 mm (wrong units?) -> check,
    naming the set's expected_noise; ``--expected-noise tracker=5e-5`` (0.017..0.15 mm)
    overrides it -> use. The estimate itself is the same, and within its 3-sigma bounds
    of the truth."""
    plain = tracker_set()
    baseline = estimate_set(plain, unknowns=UNKNOWNS)
    assert baseline.diagnostics["verdict"]["status"] == "use"
    bounds = 3 * np.sqrt(np.diag(baseline.covariance)[3:])
    assert position_error(plain, baseline) < float(np.linalg.norm(bounds))

    cs = tracker_set({"sigma": 1e-3})
    assert cs.version == 2 and cs.expected_noise == {"tracker.sigma": 1e-3}
    estimate = estimate_set(cs, unknowns=UNKNOWNS)
    np.testing.assert_allclose(
        estimate.T_planned_actual.matrix(), baseline.T_planned_actual.matrix(), atol=1e-12
    )
    checked = estimate.diagnostics["verdict"]
    assert checked["status"] == "check"
    (reason,) = checked["reasons"]
    assert reason.startswith("tracker's stated sigma 5e-05 m is below the set's expected_noise")
    assert "0.000333..0.003 m" in reason and "wrong units" in reason
    assert "plausible range" not in reason and "--expected-noise gives" not in reason

    overridden = verdict(cs, "tracker=5e-5")
    assert overridden == {"status": "use", "reasons": [], "notes": [], "interval_factor": 1.0}
    # ...and a command-line range that also excludes it is the one the reason names
    (reason,) = verdict(cs, "tracker.sigma=1e-4:2e-4")["reasons"]
    assert "below the range --expected-noise gives 0.0001..0.0002 m" in reason


def test_a_set_range_that_holds_the_noise_passes_and_one_that_does_not_checks():
    """The set's [low, high] as written (no widening): [2e-5, 1e-4] holds 5e-5, while
    [6e-5, 1e-4] and [1e-5, 4e-5] do not (above their high: the robot model first)."""
    assert verdict(tracker_set({"sigma": [2e-5, 1e-4]}))["status"] == "use"
    (below,) = verdict(tracker_set({"sigma": [6e-5, 1e-4]}))["reasons"]
    assert "is below the set's expected_noise 6e-05..0.0001 m" in below
    (above,) = verdict(tracker_set({"sigma": [1e-5, 4e-5]}))["reasons"]
    assert "is above the set's expected_noise 1e-05..4e-05 m" in above
    assert "robot model" in above and above.index("robot model") < above.index("units")


def test_an_estimated_noise_is_held_to_the_sets_range():
    """The sigma withheld: estimated from 111 degrees of freedom near the true 5e-5 m (its
    relative sd ~ 1 / sqrt(2 * 111) = 7 %), inside 2.5e-5..1e-4, outside 1e-3 / 3..3e-3."""
    cs = tracker_set({"sigma": [2.5e-5, 1e-4]}, stated=False)
    estimate = estimate_set(cs, unknowns=UNKNOWNS)
    sigma = estimate.diagnostics["noise"]["tracker"]["sigma"]
    assert sigma == pytest.approx(TRUE_SIGMA, rel=0.25)
    assert estimate.diagnostics["verdict"]["status"] == "use"
    (reason,) = verdict(tracker_set({"sigma": 1e-3}, stated=False))["reasons"]
    assert reason.startswith("tracker's estimated sigma") and "the set's expected_noise" in reason


def test_the_command_line_wins_per_quantity_and_a_bare_sensor_key_for_all():
    """A pose tracker's two quantities: the set gives sigma_position, the command line
    sigma_rotation; each comes from its own source, and ``board=...`` overrides both."""
    in_set = {"board.sigma_position": (1e-4, 5e-4), "other.sigma_rotation": 7e-3}

    def source(quantity, *cli):
        bounds = plausible_range(
            "board", "pose-tracker", quantity, parse_expected_noise(cli), in_set=in_set
        )
        return bounds.source, bounds.low, bounds.high

    assert source("sigma_position") == ("the set's expected_noise", 1e-4, 5e-4)
    assert source("sigma_rotation") == ("a pose-tracker's plausible range", 1e-5, 5e-2)
    cli = ("board.sigma_rotation=2e-3",)
    assert source("sigma_position", *cli) == ("the set's expected_noise", 1e-4, 5e-4)
    rotation = source("sigma_rotation", *cli)
    assert rotation[0] == "the range --expected-noise gives"
    assert rotation[1:] == pytest.approx((2e-3 / 3, 6e-3), rel=1e-15)
    for quantity in ("sigma_position", "sigma_rotation"):
        assert source(quantity, "board=3e-4:4e-4") == (
            "the range --expected-noise gives",
            3e-4,
            4e-4,
        )
    # a single value in the set is widened by the factor, as on the command line
    bounds = plausible_range("other", "pose-tracker", "sigma_rotation", in_set=in_set)
    assert (bounds.low, bounds.high) == pytest.approx((7e-3 / 3, 2.1e-2), rel=1e-15)
    assert math.isclose(bounds.high / bounds.low, EXPECTED_FACTOR**2)


def test_fusion_calibrate_reads_the_sets_expected_noise(tmp_path, capsys):
    """End to end: the field in a file, the command line over it."""
    cs = tracker_set({"sigma": 1e-3})
    path = tmp_path / "expected.json"
    doc = json.loads(SET.read_text())
    doc["sensors"]["tracker"]["expected_noise"] = {"sigma": 1e-3}
    path.write_text(json.dumps(doc))
    assert read_calibration_set(path).expected_noise == cs.expected_noise
    argv = ["calibrate", str(path), "--unknowns", "base,target"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "verdict   CHECK" in out and "the set's expected_noise" in out
    assert main([*argv, "--expected-noise", "tracker=5e-5"]) == 0
    assert "verdict   USE" in capsys.readouterr().out

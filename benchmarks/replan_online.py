"""Benchmark rows for online replanning (``python benchmarks/replan_online.py``).

:func:`online_rows` yields ``(name, seconds, baseline)`` rows like ``benchmarks/run.py``'s
``rows()`` (a baseline is ``(label, seconds)`` or None): the paper-experiment stream
(112 readings over the first 4 s) replayed into a schedule, and a 20 s §5.3 run at 1 kHz
with the estimates blended in over 0.5 s, against the same run with the last estimate
known from the start. Target: the online run within 2x of the known-T run.
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterator

from timing import Row, median_seconds  # benchmarks/ is on the path: run as scripts

from fusion.evaluation.synthesis import ZEBRA_ZERO_HOME, preset, simulate
from fusion.format import reading_to_dict
from fusion.replan.blend import OnlineLaw, rate_step_bound, schedule_from_stream
from fusion.replan.control import PoseLaw
from fusion.replan.simulation import simulate_replan
from fusion.replan.trajectories import CircleTrajectory, TrajectorySamples
from fusion.sensors import load_robot


def online_rows() -> Iterator[Row]:
    """The online rows: stream replay, plan, 20 s run at 1 kHz, the step bound."""
    cs = simulate(preset("paper-experiment")).calibration_set
    n = len(cs.measurements)
    lines = [
        json.dumps({**reading_to_dict(r), "t": 4.0 * i / n}) for i, r in enumerate(cs.measurements)
    ]
    yield (
        f"stream replay into a schedule ({n} lines)",
        median_seconds(lambda: schedule_from_stream(cs, lines, io.StringIO()), repeat=3),
        None,
    )
    schedule = schedule_from_stream(cs, lines, io.StringIO())
    robot, circle, T_true = load_robot(cs), CircleTrajectory(duration=20.0), cs.truth.pose3()
    law = OnlineLaw(schedule, method="pose", tau=0.5)

    def run(law):
        return simulate_replan(robot, circle, law, T_true, q_guess=ZEBRA_ZERO_HOME)

    samples: TrajectorySamples = circle.sample([i * 5e-4 for i in range(40001)])
    yield (
        f"online plan, {len(schedule.entries)} blends, 40 001 samples",
        median_seconds(lambda: law.plan(samples), repeat=3),
        ("constant T plan", median_seconds(lambda: PoseLaw(T_true).plan(samples), repeat=3)),
    )
    yield (
        "§5.3 online, 20 s at 1 kHz (20 000 steps)",
        median_seconds(lambda: run(law), repeat=3),
        ("§5.3 known T, same run", median_seconds(lambda: run(PoseLaw(schedule.final)), repeat=3)),
    )
    result = run(law)
    yield (
        "joint-rate step bound of that run",
        median_seconds(lambda: rate_step_bound(robot, circle, law, result, T_true), repeat=3),
        None,
    )


def main() -> None:
    for name, ours, baseline in online_rows():
        line = f"{name:44s} {ours * 1e3:10.2f} ms"
        if baseline:
            label, theirs = baseline
            line += f"   {label:26s} {theirs * 1e3:10.2f} ms {theirs / ours:6.2f}x"
        print(line, flush=True)


if __name__ == "__main__":
    main()

"""Load: ``fusion stream`` over many lines, some malformed: ``python benchmarks/load.py``.

Streams ``--lines`` lines (default 10^6; the paper experiment's readings repeated, a
``--bad`` fraction of them malformed) through the command, and prints the lines per
second, the bad lines reported (each must be, with its number) and the peak resident
memory, with the peak of a run a tenth as long to show it is flat.
"""

from __future__ import annotations

import argparse
import json
import random
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SET = ROOT / "datasets" / "paper-experiment.json"


def write_stream(path: Path, n: int, bad: float, seed: int) -> set[int]:
    from fusion.format import read_calibration_set, reading_to_dict

    cs = read_calibration_set(SET)
    readings = [json.dumps(reading_to_dict(r)) for r in cs.measurements]
    rng, bad_lines = random.Random(seed), set()
    with path.open("w") as stream:
        for number in range(1, n + 1):
            if rng.random() < bad:
                bad_lines.add(number)
                stream.write('{"sensor": "encoders", "point": \n')
            else:
                stream.write(readings[number % len(readings)] + "\n")
    return bad_lines


def run(path: Path) -> tuple[float, int, list[int]]:
    """Wall time [s], peak RSS [bytes] of the command, the line numbers it reported bad."""
    start = time.perf_counter()
    with path.open() as stdin:
        done = subprocess.run(
            [sys.executable, "-m", "fusion.cli", "stream", "--set", str(SET)],
            stdin=stdin,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            check=True,
        )
    seconds = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024  # Linux: KiB
    reported = [int(line.split()[3].rstrip(":")) for line in done.stderr.splitlines()]
    return seconds, peak, reported


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lines", type=int, default=1_000_000)
    parser.add_argument("--bad", type=float, default=0.01)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        for n in (args.lines // 10, args.lines):  # the short run first: ru_maxrss only grows
            path = Path(tmp) / f"stream{n}.jsonl"
            bad = write_stream(path, n, args.bad, args.seed)
            seconds, peak, reported = run(path)
            every = reported == sorted(bad)
            ok &= every
            print(
                f"{n:9d} lines: {n / seconds:8.0f} lines/s ({seconds:.1f} s), "
                f"{len(reported)} bad lines reported of {len(bad)} "
                f"({'each with its number' if every else 'MISMATCH'}), "
                f"peak RSS so far {peak / 2**20:.0f} MiB",
                flush=True,
            )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

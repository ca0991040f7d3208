"""Fuzz campaign over every reader: ``python benchmarks/fuzz.py --minutes M [--seed S]``.

Feeds each reader of tests/fuzzing.py an equal share of the time with mutated inputs and
prints, per reader, how many inputs it tried and what escaped (anything but a valid object
or a FusionError); exit code 1 if anything did. ``--json PATH`` also writes the counts.
"""

from __future__ import annotations

import argparse
import collections
import json
import random
import sys
import tempfile
import time
import traceback
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.fuzzing import TARGETS, escape, mutate


def campaign(minutes: float, seed: int) -> dict:
    rng = random.Random(seed)
    share = 60.0 * minutes / len(TARGETS)
    report = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in TARGETS:
            folder = Path(tmp) / name
            folder.mkdir()
            tried, escaped, start = 0, collections.Counter(), time.perf_counter()
            while time.perf_counter() - start < share:
                error = escape(name, mutate(name, rng), folder)
                tried += 1
                if error is not None:
                    frame = traceback.extract_tb(error.__traceback__)[-1]
                    where = f"{Path(frame.filename).name}:{frame.lineno}"
                    escaped[f"{type(error).__name__} at {where}: {str(error)[:120]}"] += 1
            report[name] = {"inputs": tried, "escaped": dict(escaped)}
            print(f"{name:12s} {tried:9d} inputs, {sum(escaped.values())} escaped", flush=True)
            for what, count in escaped.most_common(10):
                print(f"    {count:6d}  {what}")
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=1.0, help="campaign length")
    parser.add_argument("--seed", type=int, default=0, help="seed of the mutations")
    parser.add_argument("--json", type=Path, help="also write the counts here")
    args = parser.parse_args(argv)
    report = campaign(args.minutes, args.seed)
    total = sum(r["inputs"] for r in report.values())
    escapes = sum(sum(r["escaped"].values()) for r in report.values())
    print(f"{'all':12s} {total:9d} inputs, {escapes} escaped")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 1 if escapes else 0


if __name__ == "__main__":
    sys.exit(main())

"""Fuzzing the readers: mutations of real inputs, and the readers they are fed to.

Every reader of a file a user can hand us — a calibration set, a result, a stream line, a
filter state, a tracker CSV export, a ROS bag — is fed mutated copies of a good input.
Whatever the input, a reader gives a valid object or a :class:`~fusion.errors.FusionError`;
anything else *escapes* and is a bug. Mutations are structural (a key deleted, duplicated
or retyped, NaN/Infinity, huge numbers, deep nesting, broken Unicode) and byte-level
(bits flipped, ranges cut, copied or inserted, the file truncated).

Used by ``tests/test_fuzz.py`` (hypothesis draws the seeds, a bounded count) and by
``python benchmarks/fuzz.py --minutes M`` (long campaigns).
"""

from __future__ import annotations

import contextlib
import json
import random
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from pathlib import Path

from fusion.data import datasets_dir
from fusion.errors import FusionError

ROOT = Path(__file__).resolve().parents[1]

# -- mutations --------------------------------------------------------------------------------

_ODD_VALUES = [
    None,
    True,
    0,
    -1,
    1e308,
    -1e308,
    10**400,
    "",
    "x" * 10_000,
    "\ud800",
    "é\u0000",
    [],
    {},
    [[[]]],
    {"": None},
]
_ODD_NUMBERS = ["NaN", "Infinity", "-Infinity", "1e999", "-0", "1" * 400, "0x10", "1.", ".5"]


def _paths(doc, prefix=()):
    yield prefix, doc
    if isinstance(doc, dict):
        for key, value in doc.items():
            yield from _paths(value, (*prefix, key))
    elif isinstance(doc, list):
        for i, value in enumerate(doc):
            yield from _paths(value, (*prefix, i))


def _parent(doc, path):
    for part in path[:-1]:
        doc = doc[part]
    return doc


def structural(doc, rng: random.Random) -> str:
    """The JSON text of ``doc`` with one structural mutation."""
    doc = json.loads(json.dumps(doc))
    nodes = [p for p, _ in _paths(doc) if p]
    path = rng.choice(nodes)
    parent, key = _parent(doc, path), path[-1]
    kind = rng.randrange(7)
    if kind == 0:  # delete
        del parent[key]
    elif kind == 1:  # retype
        parent[key] = rng.choice(_ODD_VALUES)
    elif kind == 2:  # deep nesting (text level: json itself would recurse)
        depth = rng.choice([10, 1000, 100_000])
        inner = json.dumps(parent[key])
        parent[key] = "@@nested@@"
        return json.dumps(doc).replace('"@@nested@@"', "[" * depth + inner + "]" * depth)
    elif kind == 3 and isinstance(parent, list):  # duplicate an element
        parent.insert(key, json.loads(json.dumps(parent[key])))
    elif kind == 4 and isinstance(parent, dict):  # a key given twice (text level)
        text = json.dumps(doc)
        needle = json.dumps(key) + ":"
        at = text.find(needle)
        if at >= 0:
            return text[:at] + needle + " 0, " + text[at:]
    elif kind == 5:  # a number that is not one (text level)
        marker = "987654321.123"
        parent[key] = float(marker)
        return json.dumps(doc).replace(marker, rng.choice(_ODD_NUMBERS))
    else:  # swap with another node's value
        other = rng.choice(nodes)
        with contextlib.suppress(KeyError, IndexError, TypeError):
            parent[key] = json.loads(json.dumps(_parent(doc, other)[other[-1]]))
    return json.dumps(doc, ensure_ascii=rng.random() < 0.5)


def byte_level(data: bytes, rng: random.Random) -> bytes:
    """``data`` with one to four byte-level mutations."""
    data = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        if not data:
            data += bytes([rng.randrange(256)])
        at = rng.randrange(len(data))
        kind = rng.randrange(6)
        if kind == 0:
            data[at] ^= 1 << rng.randrange(8)
        elif kind == 1:
            del data[at : at + rng.randint(1, 64)]
        elif kind == 2:
            data[at:at] = data[at : at + rng.randint(1, 64)]
        elif kind == 3:
            data[at:at] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
        elif kind == 4:
            del data[at:]
        else:
            data[at:at] = rng.choice([b"\xff\xfe", b"\xc3", b"\xed\xa0\x80", b"\x00", b"NaN"])
    return bytes(data)


# -- targets ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Target:
    """A reader, the good input its mutations start from, and how to feed it."""

    name: str
    seed: Callable[[], bytes]
    read: Callable[[bytes, Path], object]
    json_input: bool = True  # structural mutations apply


def _text(path: Path) -> bytes:
    return path.read_bytes()


def _read_set(data: bytes, folder: Path):
    from fusion.format import read_calibration_set
    from fusion.sensors import build_models

    path = folder / "set.json"
    path.write_bytes(data)
    build_models(read_calibration_set(path))


@cache
def _result_bytes() -> bytes:
    from fusion.estimators.graph import graph
    from fusion.format import read_calibration_set
    from fusion.format.result import calibration_result_to_dict
    from fusion.sensors import build_models

    cs = read_calibration_set(datasets_dir() / "paper-experiment-kinematic.json")
    result = graph(build_models(cs), unknowns=("base", "joint-offsets")).to_result(cs)
    return json.dumps(calibration_result_to_dict(result)).encode()


def _read_result(data: bytes, folder: Path):
    from fusion.format import read_calibration_result

    path = folder / "result.json"
    path.write_bytes(data)
    read_calibration_result(path).urdf_path()


@cache
def _calibrator_set():
    from fusion.format import read_calibration_set

    return read_calibration_set(datasets_dir() / "paper-experiment.json")


def _line_bytes() -> bytes:
    from fusion.format import reading_to_dict

    cs = _calibrator_set()
    return json.dumps({**reading_to_dict(cs.measurements[0]), "t": 1.5}).encode()


def _read_line(data: bytes, folder: Path):
    calibrator = _warm_calibrator()
    result = calibrator.take_line(data.decode("utf-8", "surrogateescape"))
    if result.error is not None and not isinstance(result.error, FusionError):
        raise result.error


@cache
def _warm_calibrator():
    from fusion.estimators.online import OnlineCalibrator

    cs = _calibrator_set()
    calibrator = OnlineCalibrator(cs)
    for reading in cs.measurements[:40]:
        calibrator.update(reading)
    return calibrator


@cache
def _state_bytes() -> bytes:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "state.json"
        _warm_calibrator().save(path)
        return path.read_bytes()


def _read_state(data: bytes, folder: Path):
    from fusion.estimators.online import OnlineCalibrator

    path = folder / "state.json"
    path.write_bytes(data)
    OnlineCalibrator.load(path, _calibrator_set())


def _csv_bytes() -> bytes:
    header = "time,j1,j2,j3,j4,j5,j6,x,y,z,qw,qx,qy,qz"
    rows = [
        f"{i * 0.5},{0.1 * i},0.2,0.3,0.4,0.5,0.6,{100 + i},{200 - i},{300 + 2 * i},1,0,0,0"
        for i in range(8)
    ]
    return ("\n".join([header, *rows]) + "\n").encode()


def _read_csv(data: bytes, folder: Path):
    from fusion.recordings.tables import read_tracker_csv

    path = folder / "tracker.csv"
    path.write_bytes(data)
    names = ("j1", "j2", "j3", "j4", "j5", "j6")
    read_tracker_csv(path, names, [False] * 6, length_unit="mm", angle_unit="rad")


RULES = None  # the pairing rules' defaults (set below: the import is not cheap)


@cache
def _bag_bytes() -> bytes:
    from fusion.data import robot_urdf
    from fusion.recordings.synthetic import ur5_plan, write_recording
    from fusion.robot import Robot

    robot = Robot(*robot_urdf("ur5"))
    with tempfile.TemporaryDirectory() as tmp:
        plan = ur5_plan(robot, n_poses=4, seed=1, joint_rate=50.0, tracker_rate=10.0)
        path = write_recording(plan, robot, Path(tmp) / "run.bag", "ros1")
        return path.read_bytes()


def _read_bag(data: bytes, folder: Path):
    from fusion.recordings.pairing import PairingRules
    from fusion.recordings.rosbag import read_recording

    global RULES
    RULES = RULES or PairingRules()
    path = folder / "run.bag"
    path.write_bytes(data)
    names = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint")
    names += ("wrist_1_joint", "wrist_2_joint", "wrist_3_joint")
    topics = {"/tracker/point": "point"}
    read_recording([path], names, joint_topic="/joint_states", trackers=topics, rules=RULES)


TARGETS = {
    t.name: t
    for t in (
        Target("set", lambda: _text(datasets_dir() / "paper-experiment.json"), _read_set),
        Target("result", _result_bytes, _read_result),
        Target("stream-line", _line_bytes, _read_line),
        Target("state", _state_bytes, _read_state),
        Target("tracker-csv", _csv_bytes, _read_csv, json_input=False),
        Target("rosbag", _bag_bytes, _read_bag, json_input=False),
    )
}


@cache
def seed_of(name: str) -> bytes:
    return TARGETS[name].seed()


def mutate(name: str, rng: random.Random) -> bytes:
    """One mutated input for target ``name``."""
    data = seed_of(name)
    if TARGETS[name].json_input and rng.random() < 0.6:
        return structural(json.loads(data), rng).encode("utf-8", "surrogatepass")
    return byte_level(data, rng)


def escape(name: str, data: bytes, folder: Path) -> BaseException | None:
    """What the reader let escape on ``data`` (None: a valid object or a FusionError)."""
    try:
        TARGETS[name].read(data, folder)
    except FusionError:
        return None
    except Exception as exc:  # what the fuzzing looks for
        return exc
    return None

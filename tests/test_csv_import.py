"""Tracker exports as CSV (``fusion import csv --format tracker-joints``): units stated,
never guessed; columns found by name; bad cells named by line and column."""

from __future__ import annotations

import csv
from pathlib import Path

import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fusion.cli import main
from fusion.format import read_calibration_set
from tests.conftest import ZEBRA_URDF

ZEBRA_JOINTS = ("waist", "shoulder", "elbow", "wrist_roll", "wrist_pitch", "tool_roll")
#: The Zebra ZERO's limits [deg] (models/zebra_zero.urdf, written out here).
ZEBRA_LOWER_DEG = np.array([-180.0, -30.0, -30.0, -180.0, -180.0, -180.0])
ZEBRA_UPPER_DEG = np.array([180.0, 200.0, 100.0, 180.0, 180.0, 180.0])
#: Joints drawn in [-1, 1] rad, within the limits (the shoulder and elbow stop at -30 deg).
DRAW_LOW = np.maximum(-1.0, np.deg2rad(ZEBRA_LOWER_DEG))


def write_table(path: Path, rows, *, mm: bool, deg: bool, pose: bool, shuffle: bool = False):
    """``rows`` of (t, joints [rad], position [m], wxyz, sigma [m]) in the units asked."""
    length = 1e3 if mm else 1.0
    angle = 180 / np.pi if deg else 1.0
    columns = ["time", *ZEBRA_JOINTS, "x", "y", "z"]
    columns += ["qw", "qx", "qy", "qz", "sigma_position", "sigma_rotation"] if pose else ["sigma"]
    if shuffle:
        columns = columns[::-1]
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        for t, joints, position, wxyz, sigma in rows:
            row = {"time": repr(float(t))}
            row |= {n: repr(float(q * angle)) for n, q in zip(ZEBRA_JOINTS, joints, strict=True)}
            row |= {c: repr(float(v * length)) for c, v in zip("xyz", position, strict=True)}
            if pose:
                row |= dict(
                    zip(("qw", "qx", "qy", "qz"), (repr(float(c)) for c in wxyz), strict=True)
                )
                row |= {
                    "sigma_position": repr(float(sigma * length)),
                    "sigma_rotation": repr(float(2 * sigma * angle)),
                }
            else:
                row["sigma"] = repr(float(sigma * length))
            writer.writerow(row)


def rows_of(seed: int, n: int = 6):
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        R = gtsam.Rot3.Expmap(rng.normal(size=3))
        q = R.toQuaternion()
        rows.append(
            (
                0.5 * i,
                rng.uniform(DRAW_LOW, 1.0, 6),
                rng.uniform(-1, 1, 3),
                (q.w(), q.x(), q.y(), q.z()),
                1e-4,
            )
        )
    return rows


def imported(
    tmp_path: Path, name: str, *, mm: bool, deg: bool, pose: bool, seed: int, shuffle=False
):
    table = tmp_path / f"{name}.csv"
    write_table(table, rows_of(seed), mm=mm, deg=deg, pose=pose, shuffle=shuffle)
    out = tmp_path / f"{name}.json"
    argv = ["import", "csv", str(table), "--urdf", str(ZEBRA_URDF), "--tip", "tool_tip"]
    units = ["--length-unit", "mm" if mm else "m", "--angle-unit", "deg" if deg else "rad"]
    assert main([*argv, *units, "-o", str(out)]) == 0
    return read_calibration_set(out)


@settings(max_examples=10)
@given(seed=st.integers(0, 2**16), pose=st.booleans())
def test_millimetres_and_degrees_give_the_set_metres_and_radians_give(tmp_path_factory, seed, pose):
    tmp_path = tmp_path_factory.mktemp("csv")
    si = imported(tmp_path, "si", mm=False, deg=False, pose=pose, seed=seed)
    other = imported(tmp_path, "mm_deg", mm=True, deg=True, pose=pose, seed=seed, shuffle=True)
    assert si.sensors == other.sensors and len(si.measurements) == 6
    for a, b in zip(si.measurements, other.measurements, strict=True):
        np.testing.assert_allclose(a.joints, b.joints, rtol=1e-12, atol=1e-15)
        if pose:
            np.testing.assert_allclose(a.pose.position, b.pose.position, rtol=1e-12)
        else:
            np.testing.assert_allclose(a.position, b.position, rtol=1e-12)
        np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-9)
    # and the values are the ones written, in SI
    first = rows_of(seed)[0]
    np.testing.assert_allclose(si.measurements[0].joints, first[1], rtol=1e-15)
    expected = np.diag([4e-8] * 3 + [1e-8] * 3) if pose else 1e-8 * np.eye(3)
    np.testing.assert_allclose(si.measurements[0].covariance, expected, rtol=1e-9)


@pytest.mark.parametrize("missing", ["--length-unit", "--angle-unit"])
def test_a_missing_unit_option_is_exit_2_saying_which(tmp_path, capsys, missing):
    table = tmp_path / "t.csv"
    write_table(table, rows_of(0), mm=False, deg=False, pose=False)
    argv = ["import", "csv", str(table), "--urdf", str(ZEBRA_URDF), "--tip", "tool_tip"]
    units = {"--length-unit": "m", "--angle-unit": "rad"}
    del units[missing]
    flat = [x for pair in units.items() for x in pair]
    assert main([*argv, *flat, "-o", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and missing in err


def test_a_bad_cell_names_the_line_and_the_column(tmp_path, capsys):
    table = tmp_path / "t.csv"
    write_table(table, rows_of(0), mm=False, deg=False, pose=False)
    text = table.read_text().splitlines()
    cells = text[3].split(",")
    cells[2] = "n/a"  # the shoulder of the third reading
    text[3] = ",".join(cells)
    table.write_text("\n".join(text) + "\n")
    argv = ["import", "csv", str(table), "--urdf", str(ZEBRA_URDF), "--tip", "tool_tip"]
    assert (
        main([*argv, "--length-unit", "m", "--angle-unit", "rad", "-o", str(tmp_path / "x.json")])
        == 2
    )
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "line 4, column shoulder" in err and "n/a" in err
    assert not (tmp_path / "x.json").exists()


def test_an_excel_bom_is_read_and_a_header_alone_says_no_rows(tmp_path, capsys):
    table = tmp_path / "t.csv"
    write_table(table, rows_of(1), mm=False, deg=False, pose=False)
    table.write_bytes(b"\xef\xbb\xbf" + table.read_bytes())  # Excel's UTF-8 mark
    argv = ["import", "csv", str(table), "--urdf", str(ZEBRA_URDF), "--tip", "tool_tip"]
    units = ["--length-unit", "m", "--angle-unit", "rad"]
    assert main([*argv, *units, "-o", str(tmp_path / "ok.json")]) == 0
    header_only = tmp_path / "h.csv"
    header_only.write_text(table.read_text(encoding="utf-8-sig").splitlines()[0] + "\n")
    argv[2] = str(header_only)
    assert main([*argv, *units, "-o", str(tmp_path / "x.json")]) == 2
    assert "no rows" in capsys.readouterr().err


def csv_argv(table: Path, out: Path, angle_unit: str) -> list[str]:
    argv = ["import", "csv", str(table), "--urdf", str(ZEBRA_URDF), "--tip", "tool_tip"]
    return [*argv, "--length-unit", "m", "--angle-unit", angle_unit, "-o", str(out)]


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**16), pose=st.booleans())
def test_a_table_in_degrees_read_as_radians_is_refused_naming_the_unit_option(
    tmp_path_factory, seed, pose
):
    """Written in degrees, imported with --angle-unit rad: exit 2, one line naming the first
    cell outside its joint's limits (line and column, found here from the URDF's degrees),
    its value, that these look like degrees, and --angle-unit deg; nothing written."""
    import io
    from contextlib import redirect_stderr

    tmp_path = tmp_path_factory.mktemp("deg")
    table, out = tmp_path / "t.csv", tmp_path / "t.json"
    rows = rows_of(seed)
    write_table(table, rows, mm=False, deg=True, pose=pose)
    lower = np.deg2rad(ZEBRA_LOWER_DEG) - 0.01  # the tolerance: 0.01 rad
    upper = np.deg2rad(ZEBRA_UPPER_DEG) + 0.01
    cells = [[float(repr(float(q * 180 / np.pi))) for q in row[1]] for row in rows]
    line, column = next(
        (k + 2, j)
        for k, values in enumerate(cells)
        for j, value in enumerate(values)
        if not lower[j] <= value <= upper[j]
    )
    with redirect_stderr(io.StringIO()) as err:
        assert main(csv_argv(table, out, "rad")) == 2
    text = err.getvalue()
    assert text.count("\n") == 1
    assert f"{table}: line {line}, column {ZEBRA_JOINTS[column]}: " in text
    assert f"got {round(cells[line - 2][column], 9)!r};" in text
    assert text.endswith(
        "these look like degrees: the file was read with --angle-unit rad; import it with "
        "--angle-unit deg\n"
    )
    assert not out.exists()
    assert main(csv_argv(table, out, "deg")) == 0  # as the message says


@pytest.mark.parametrize(("elbow_deg", "code"), [(100.5, 0), (101.0, 2), (-30.5, 0), (-31.0, 2)])
def test_a_joint_at_its_stop_in_degrees_is_held_to_the_tolerance_in_degrees(
    tmp_path, capsys, elbow_deg, code
):
    """--angle-unit deg: the elbow (-30 .. 100 deg) 0.5 deg past a stop is within the
    tolerance (0.01 rad = 0.573 deg), 1 deg past it is refused, value, limits and tolerance
    in the file's degrees."""
    rows = rows_of(0)
    t, joints, position, wxyz, sigma = rows[2]
    joints = joints.copy()
    joints[2] = np.deg2rad(elbow_deg)
    rows[2] = (t, joints, position, wxyz, sigma)
    table = tmp_path / "t.csv"
    write_table(table, rows, mm=False, deg=True, pose=False)
    assert main(csv_argv(table, tmp_path / "t.json", "deg")) == code
    err = capsys.readouterr().err
    if code == 0:
        assert err == ""
        cs = read_calibration_set(tmp_path / "t.json")
        assert cs.measurements[2].joints[2] == pytest.approx(np.deg2rad(elbow_deg), rel=1e-12)
        return
    assert err == (
        f"fusion: error: {table}: line 4, column elbow: joint 'elbow' outside its URDF limits; "
        f"got {elbow_deg!r}; expected a value within [-30, 100] deg (its URDF limits, to 0.573 "
        "deg)\n"
    )

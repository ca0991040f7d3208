"""fusion demo: one run on the shipped datasets; its report's tables, figures and numbers."""

from __future__ import annotations

import base64
import contextlib
import io
import json
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from fusion.cli import main
from fusion.tools.demo import DEMO_SETS, ESTIMATORS, SUBSETS, TRIALS
from tests.report_html import ReportParser, as_number, check_estimate_row, runs_of, same

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
TABLES = [
    "estimates",
    "bounds",
    "residuals",
    "truth-errors",
    "montecarlo",
    "rmse",
    "crlb",
    "efficiency",
    "replanning",
]
ESTIMATOR_LABELS = ESTIMATORS.split(",")
SUBSET_LABELS = SUBSETS.split(";")
#: The replanning requirement: on the plan by the end of the 5 s horizon [m].
REPLAN_TOLERANCE = 1e-4


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """`fusion demo --out DIR` once (the default Monte Carlo size); its outputs, parsed."""
    out = tmp_path_factory.mktemp("demo") / "fusion-demo"
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = main(["demo", "--out", str(out), "--no-progress"])
    parser = ReportParser()
    parser.feed((out / "report.html").read_text(encoding="utf-8"))
    parser.close()
    results = json.loads((out / "results.json").read_text(encoding="utf-8"))
    return {
        "out": out,
        "code": code,
        "stdout": stdout.getvalue(),
        "stderr": stderr.getvalue(),
        "parser": parser,
        "results": results,
    }


# -- the command --------------------------------------------------------------------------------


def test_the_demo_exits_0_and_prints_a_summary_naming_the_report(demo):
    assert demo["code"] == 0, demo["stderr"]
    lines = demo["stdout"].strip().splitlines()
    assert lines[-1] == f"report: {demo['out'] / 'report.html'}"
    assert 5 <= len(lines) <= 15  # short
    text = demo["stdout"]
    for name in ("paper-experiment-n50", "paper-experiment-n50-images", "paper-simulation-n18"):
        assert f"{name}:" in text
    assert "Monte Carlo" in text and "replanning circle" in text and "velocity-space" in text


def test_the_report_files_are_written(demo):
    out, results = demo["out"], demo["results"]
    for name in ("report.html", "report.md", "results.json"):
        assert (out / name).stat().st_size > 1000, name
    for run in results["replanning"]:
        for name in ("trajectory", "tracking", "summary", "fig5", "fig6"):
            assert (out / run["files"][name]).stat().st_size > 100, run["files"][name]
    assert not list(out.rglob(".*.tmp"))


def test_a_bad_out_exits_2_with_one_line(tmp_path, capsys):
    existing = tmp_path / "a-file"
    existing.write_text("not a folder")
    code = main(["demo", "--out", str(existing)])
    captured = capsys.readouterr()
    assert code == 2
    assert len(captured.err.strip().splitlines()) == 1, captured.err
    assert "--out" in captured.err and existing.name in captured.err
    assert existing.read_text() == "not a folder"


def test_bad_trials_exit_2_with_one_line_before_writing(tmp_path, capsys):
    out = tmp_path / "never"
    code = main(["demo", "--out", str(out), "--trials", "-1"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "--trials" in err
    assert not out.exists()


# -- the report: tables -------------------------------------------------------------------------


def test_the_html_has_every_named_table_with_numbers(demo):
    parser, results = demo["parser"], demo["results"]
    assert results["tables"] == TABLES
    assert list(parser.tables) == TABLES
    for name in TABLES:
        table = parser.tables[name]
        assert table["rows"], name
        assert all(len(row) == len(table["columns"]) for row in table["rows"]), name
        numbers = [as_number(c) for row in table["rows"] for c in row[3:]]
        assert sum(n is not None for n in numbers) >= 6, name
    columns = {name: " | ".join(parser.tables[name]["columns"]) for name in TABLES}
    for name, wanted in {
        "estimates": ("Iterations", "Runtime [ms]", "x [mm]", "φ [deg]", "Outliers"),
        "bounds": ("3σ x [mm]", "3σ φ [deg]", "3σ ψ [deg]", "3σ ωz [mrad]"),
        "residuals": ("Sensor", "RMS", "Unit"),
        "truth-errors": ("Position error [mm]", "Rotation error [mrad]"),
        "montecarlo": ("Failures", "Mean NEES", "Verdict"),
        "rmse": ("ωx [mrad]", "vz [mm]"),
        "crlb": ("ωx [mrad]", "vz [mm]"),
        "efficiency": ("ωx", "vz"),
        "replanning": ("Final position error [mm]", "Max position error from t [mm]"),
    }.items():
        for column in wanted:
            assert column in columns[name], (name, column)


def test_every_set_estimator_and_subset_is_compared(demo):
    results = demo["results"]
    assert results["estimators"] == ESTIMATOR_LABELS
    assert results["sensor_subsets"] == SUBSET_LABELS
    assert [e["source"] and Path(e["source"]).stem for e in results["sets"]] == list(DEMO_SETS)
    rows = demo["parser"].tables["estimates"]["rows"]
    keys = [(row[0], row[1], row[2]) for row in rows]
    compared = [(entry["name"], run) for entry in results["sets"] for run in entry["runs"]]
    assert [(name, run["estimator"], run["sensors_requested"]) for name, run in compared] == [
        (entry["name"], estimator, subset)
        for entry in results["sets"]
        for subset in SUBSET_LABELS
        for estimator in ESTIMATOR_LABELS
    ]
    # The runs that do not apply are left out of the tables, said once under them.
    assert keys == [
        (name, run["estimator"], run["sensors_requested"])
        for name, run in compared
        if run["status"] != "unavailable"
    ]
    html = (demo["out"] / "report.html").read_text(encoding="utf-8")
    assert "9 runs left out, as they do not apply (velocity-space [camera]: velocity-space " in html
    for entry in results["sets"]:
        for run in entry["runs"]:
            if run["estimator"] == "velocity-space" and run["sensors_requested"] != "encoders":
                # The §5.2 calibration uses the encoders only: reported, not silently reduced.
                assert run["status"] == "unavailable" and "encoders" in run["message"]
                assert run["pose"] is None
            else:
                assert run["status"] == "ok", (entry["name"], run["estimator"], run["message"])
                assert run["error_vs_truth"] is not None


def test_estimate_tables_match_results_json(demo):
    parser, results = demo["parser"], demo["results"]
    rows = parser.tables["estimates"]["rows"]
    bounds = parser.tables["bounds"]["rows"]
    runs = list(runs_of(results))
    assert len(rows) == len(bounds) == len(runs) == 3 * 5 * 4 - 9  # 9 do not apply
    for row, bound, (entry, run) in zip(rows, bounds, runs, strict=True):
        check_estimate_row(row, bound, entry, run)
        if run["pose"] is None:
            assert bound[3:] == ["—"] * 9


def test_residual_and_error_tables_match_results_json(demo):
    parser, results = demo["parser"], demo["results"]
    expected = [
        (entry, run, sensor, stats)
        for entry, run in runs_of(results)
        for sensor, stats in run["residuals"].items()
    ]
    rows = parser.tables["residuals"]["rows"]
    assert len(rows) == len(expected) > 0
    for row, (entry, run, sensor, stats) in zip(rows, expected, strict=True):
        assert row[:5] == [
            entry["name"], run["estimator"], run["sensors_requested"], sensor, str(stats["n"]),
        ]  # fmt: skip
        scale, unit = (1e3, "mm") if stats["unit"] == "m" else (1.0, "px")
        assert same(row[5], stats["rms"], scale) and row[6] == unit
    rows = parser.tables["truth-errors"]["rows"]
    runs = list(runs_of(results))
    assert len(rows) == len(runs)  # every shipped set has a truth
    for row, (_, run) in zip(rows, runs, strict=True):
        error = run["error_vs_truth"]
        assert same(row[3], error and error["position_m"], 1e3)
        assert same(row[4], error and error["rotation_rad"], 1e3)


def test_monte_carlo_tables_match_results_json(demo):
    parser, results = demo["parser"], demo["results"]
    entry = results["sets"][DEMO_SETS.index("paper-experiment")]
    for other in results["sets"]:
        if other is not entry:
            assert other["montecarlo"] is None and "no Monte Carlo" in other["montecarlo_note"]
    mc = entry["montecarlo"]
    assert mc["trials"] == results["trials"] == TRIALS and mc["runner"] == "serial"
    summary = parser.tables["montecarlo"]["rows"]
    assert len(mc["runs"]) == len(ESTIMATOR_LABELS) * len(SUBSET_LABELS)
    applied = [r for r in mc["runs"] if r["status"] != "unavailable"]  # the tables' rows
    assert len(summary) == len(applied) == len(mc["runs"]) - 3
    tables = {name: parser.tables[name]["rows"] for name in ("rmse", "crlb", "efficiency")}
    for k, run in enumerate(applied):
        row = summary[k]
        assert row[:5] == [
            entry["name"], run["estimator"], run["sensors_requested"], run["status"], str(TRIALS),
        ]  # fmt: skip
        if run["status"] != "ok":
            assert run["estimator"] == "velocity-space" and run["status"] == "unavailable"
            assert all(c == "—" for c in row[5:9])
            continue
        assert row[5] == str(run["failures"])
        if run["estimator"] != "velocity-space":  # its solver may stop short on noisy data
            assert run["failures"] == 0, run["estimator"]
        assert same(row[6], run["mean_nees"])
        assert same(row[7], run["nees_interval"][0]) and same(row[8], run["nees_interval"][1])
        assert row[9] == run["nees_verdict"]
        assert same(row[10], run["mean_position_error_m"], 1e3)
        assert same(row[11], run["mean_rotation_error_rad"], 1e3)
        assert same(row[12], run["median_elapsed_s"], 1e3)
        for name, key, scale in (
            ("rmse", "rmse", 1e3),
            ("crlb", "crlb_sigma", 1e3),
            ("efficiency", "efficiency", 1.0),
        ):
            assert tables[name][k][:3] == row[:3]
            cells = tables[name][k][3:]
            assert all(same(c, v, scale) for c, v in zip(cells, run[key], strict=True)), name
        errors = np.array([e for e in run["trial_errors"] if e is not None])
        assert len(errors) == run["successes"] == TRIALS - run["failures"]
        np.testing.assert_allclose(run["rmse"], np.sqrt(np.mean(errors**2, axis=0)), rtol=1e-12)


def _mc_run(results, estimator: str, subset: str) -> dict:
    mc = results["sets"][DEMO_SETS.index("paper-experiment")]["montecarlo"]
    (run,) = [
        r for r in mc["runs"] if (r["estimator"], r["sensors_requested"]) == (estimator, subset)
    ]
    return run


def test_the_graph_is_efficient_as_far_as_the_trial_count_can_tell(demo):
    """With n trials an efficient estimator's measured efficiency per axis is about
    n / chi2(n): at the demo's 50 trials it falls below 0.8 one time in ten per axis, so
    the check here is the floor it stays above with probability 0.999 per axis (0.58 at 50
    trials); 0.8 is asserted from 200 trials on (tests/test_report.py runs 200)."""
    results = demo["results"]
    trials = results["trials"]
    floor = trials / chi2.ppf(0.999, trials)
    if trials >= 200:
        floor = max(floor, 0.8)
    graph = _mc_run(results, "graph", "all")
    assert graph["successes"] == trials and graph["failures"] == 0
    assert min(graph["efficiency"]) >= floor, (graph["efficiency"], floor)
    assert graph["nees_verdict"] == "consistent", graph["mean_nees"]
    # The check can fail: the paper's unweighted Newton fit on all sensors does.
    newton = _mc_run(results, "newton", "all")
    assert min(newton["efficiency"]) < floor
    # Fusion beats each sensor alone (the graph's mean squared tangent error).
    fused = np.sum(np.square(graph["rmse"]))
    for sensor in ("encoders", "camera", "laser"):
        assert fused < np.sum(np.square(_mc_run(results, "graph", sensor)["rmse"])), sensor


def test_the_velocity_space_calibration_is_in_the_comparison(demo):
    results = demo["results"]
    for entry in results["sets"]:
        (run,) = [
            r
            for r in entry["runs"]
            if r["estimator"] == "velocity-space" and r["sensors_requested"] == "encoders"
        ]
        assert run["status"] == "ok" and run["sensors"] == ["encoders"]
    simulation = results["sets"][DEMO_SETS.index("paper-simulation")]
    (run,) = [
        r
        for r in simulation["runs"]
        if r["estimator"] == "velocity-space" and r["sensors_requested"] == "encoders"
    ]
    assert run["error_vs_truth"]["position_m"] < 1e-9  # noise-free: exact
    # Unweighted: with noise its reported covariance (the bound) is optimistic.
    assert _mc_run(results, "velocity-space", "encoders")["nees_verdict"] == "optimistic"


# -- the report: replanning -----------------------------------------------------------------------


def test_the_replanned_runs_are_on_the_plan_by_the_end_of_the_horizon(demo):
    runs = demo["results"]["replanning"]
    assert [(r["method"], r["estimator"]) for r in runs] == [
        ("pose", "graph"),
        ("velocity-space", "velocity-space"),
    ]
    for run in runs:
        assert run["set"] == "paper-simulation-n18" and run["trajectory"] == "circle"
        assert run["truth_known"] and run["check_after_s"] == 5.0
        assert run["max_position_error_after_m"] <= REPLAN_TOLERANCE, run["method"]
        assert run["final_position_error_m"] <= REPLAN_TOLERANCE, run["method"]
        assert run["max_orientation_error_after_rad"] <= REPLAN_TOLERANCE, run["method"]
        assert run["estimate_error_vs_truth"]["position_m"] < 1e-9
        # What the run's own summary.json says.
        summary = json.loads((demo["out"] / run["files"]["summary"]).read_text())
        assert summary["method"] == run["method"]
        assert summary["final_position_error_m"] == run["final_position_error_m"]
        assert summary["max_position_error_m"] == run["max_position_error_m"]
    velocity = runs[1]
    # The velocity-space controller starts where the unreplanned plan would put the tip
    # and catches up within the 5 s of the calibration signal (paper Fig. 5 c).
    assert velocity["initial_position_error_m"] > 0.01
    assert 0.0 < velocity["converge_time_s"] <= velocity["check_after_s"]


def test_the_replanning_table_matches_results_json(demo):
    rows = demo["parser"].tables["replanning"]["rows"]
    runs = demo["results"]["replanning"]
    assert len(rows) == len(runs) == 2
    for row, run in zip(rows, runs, strict=True):
        assert row[:3] == [run["set"], run["method"], run["estimator"]]
        error = run["estimate_error_vs_truth"]
        assert same(row[3], error["position_m"], 1e3)
        assert same(row[4], error["rotation_rad"], 1e3)
        assert same(row[5], run["initial_position_error_m"], 1e3)
        assert same(row[6], run["max_position_error_m"], 1e3)
        assert same(row[7], run["check_after_s"])
        assert same(row[8], run["max_position_error_after_m"], 1e3)
        assert same(row[9], run["max_orientation_error_after_rad"], 1e3)
        assert same(row[10], run["final_position_error_m"], 1e3)
        assert same(row[11], run["final_orientation_error_rad"], 1e3)
        assert same(row[12], run["converge_time_s"])
        assert same(row[13], run["min_singular_value"])


# -- the report: figures --------------------------------------------------------------------------


def test_every_figure_is_an_embedded_non_empty_png(demo):
    out, parser, results = demo["out"], demo["parser"], demo["results"]
    assert parser.external == []  # self-contained: nothing to fetch
    kinds = [f["kind"] for f in results["figures"]]
    # Fig. 4 (convergence) and run times per set, the campaign's errors and ellipses, and
    # each replanned run's Fig. 5 and Fig. 6.
    assert kinds.count("convergence") == kinds.count("runtime") == 3
    assert kinds.count("errors") == kinds.count("ellipses") == 1
    assert kinds.count("replanning-fig5") == kinds.count("replanning-fig6") == 2
    assert kinds.count("readings") == kinds.count("scene") == 3  # in each set's headline
    assert len(parser.images) == len(results["figures"]) == len(parser.figure_ids)
    # Figures stand beside what they explain: matched by their id, not their order.
    by_id = dict(zip(parser.figure_ids, parser.images, strict=True))
    for figure in results["figures"]:
        image = by_id["figure-" + figure["file"].replace(".png", "")]
        prefix = "data:image/png;base64,"
        assert image["src"].startswith(prefix)
        data = base64.b64decode(image["src"][len(prefix) :], validate=True)
        assert data.startswith(PNG_SIGNATURE) and len(data) > 1000
        assert data == (out / figure["file"]).read_bytes()
        assert image["alt"] == figure["title"]
    replanning = {run["files"]["fig5"] for run in results["replanning"]}
    replanning |= {run["files"]["fig6"] for run in results["replanning"]}
    assert replanning == {f["file"] for f in results["figures"] if f["kind"].startswith("repl")}


def test_markdown_has_the_tables_and_links_the_figures(demo):
    out, parser, results = demo["out"], demo["parser"], demo["results"]
    text = (out / "report.md").read_text(encoding="utf-8")
    for name, table in parser.tables.items():
        assert "| " + " | ".join(table["columns"]) + " |" in text, name
        assert "| " + " | ".join(table["rows"][0]) + " |" in text, name
    for figure in results["figures"]:
        assert f"]({figure['file']})" in text
        assert (out / figure["file"]).is_file()


# -- in a real browser ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def page(demo):
    from tests.browser import open_browser

    driver = open_browser()
    driver.get((demo["out"] / "report.html").resolve().as_uri())
    yield driver
    driver.quit()


def test_the_report_in_chromium_has_no_console_errors_and_every_image_decodes(page, demo):
    from tests.browser import full_page_screenshot

    errors = [e for e in page.get_log("browser") if e["level"] == "SEVERE"]
    assert errors == []
    images = page.execute_script(
        "return Array.from(document.images).map(i => [i.complete, i.naturalWidth, i.alt]);"
    )
    assert len(images) == len(demo["results"]["figures"])
    assert all(done and width > 0 for done, width, _ in images), images
    shot = full_page_screenshot(page, demo["out"] / "report-screenshot.png")
    print(f"full-page screenshot of the report: {shot}")  # for the reader of the CI log
    assert shot.read_bytes().startswith(PNG_SIGNATURE)


def test_the_first_screen_holds_the_first_sets_headline_and_its_numbers_are_the_results(page, demo):
    first = demo["results"]["sets"][0]
    head = first["headline"]
    box = page.execute_script(
        "const h = document.querySelector('section.headline');"
        "if (!h) return null; const r = h.querySelector('table').getBoundingClientRect();"
        "return [r.top, r.bottom, h.querySelector('h2').textContent];"
    )
    assert box is not None, "no headline"
    top, bottom, title = box
    assert top >= 0 and bottom <= 900, f"the headline table ends at {bottom} px"
    assert title.startswith(first["name"])
    rows = dict(
        page.execute_script(
            "return Array.from(document.querySelectorAll('section.headline')[0]"
            ".querySelectorAll('tr')).map(r => [r.cells[0].textContent, r.cells[1].textContent]);"
        )
    )
    position = rows["Position (planned frame, ± 3σ)"]
    shown = [float(v) for v in re.findall(r"[xyz] (-?\d+\.\d+) ±", position)]
    expected = np.array(head["pose"]["position"]) * 1e3
    np.testing.assert_allclose(shown, expected, atol=0.0005 + 1e-12)
    sigma = [float(v) for v in re.findall(r"± (\d+\.\d+) mm", position)]
    np.testing.assert_allclose(sigma, np.array(head["sigma3_position_m"]) * 1e3, atol=0.0005)
    # The orientation: each ZYX angle in degrees beside its own 3 sigma in degrees (those
    # of phi, theta, psi, not of the body axes), as results.json's headline states them.
    orientation = rows["Orientation (rpy_zyx, ± 3σ of φ, θ, ψ)"]
    shown = [float(v) for v in re.findall(r"[φθψ] (-?\d+\.\d+)° ±", orientation)]
    np.testing.assert_allclose(shown, np.rad2deg(head["pose"]["rpy_zyx"]), atol=5e-6 + 1e-12)
    sigma = [float(v) for v in re.findall(r"± (\d+\.\d+)°", orientation)]
    assert len(shown) == len(sigma) == 3, orientation
    np.testing.assert_allclose(sigma, np.rad2deg(head["sigma3_rpy_zyx_rad"]), atol=5e-6 + 1e-12)
    # On the paper's experiment (theta = psi = 0) phi turns about the body z axis, psi about
    # x: the body-axis bounds would stand beside the wrong angles.
    np.testing.assert_allclose(
        head["sigma3_rpy_zyx_rad"], head["sigma3_rotation_rad"][::-1], rtol=0.02
    )
    assert rows["Recommended"].startswith(f"{head['estimator']} [{head['sensors_requested']}]")
    assert head["estimator"] == "graph" and head["sensors_requested"] == "all"


def test_every_table_of_contents_link_resolves(page):
    links = page.execute_script(
        "return Array.from(document.querySelectorAll('nav#contents a'))"
        ".map(a => [a.getAttribute('href'), !!document.getElementById("
        "a.getAttribute('href').slice(1))]);"
    )
    assert len(links) >= 10
    assert [href for href, found in links if not found] == []


def test_the_report_of_a_10000_reading_set_is_small_and_opens_quickly(tmp_path):
    from dataclasses import replace

    from fusion.evaluation.synthesis import GridLayout, preset, simulate, write_simulated_set
    from tests.browser import open_browser

    config = replace(
        preset("paper-experiment"),
        grid=GridLayout(rows=100, cols=50, spacing=(0.001, 0.004)),
        name="big",
    )
    path = write_simulated_set(simulate(config, base_dir=tmp_path), tmp_path / "big.json")
    report = tmp_path / "report"
    args = ["compare", str(path), "--estimators", "graph,closed-form", "--report", str(report)]
    assert main([*args, "--no-progress"]) == 0
    n = len(json.loads(path.read_text())["measurements"])
    assert n >= 10_000
    size = (report / "report.html").stat().st_size
    assert size < 5e6, f"{size / 1e6:.2f} MB"
    driver = open_browser()
    try:
        driver.get((report / "report.html").resolve().as_uri())
        load_ms = driver.execute_script(
            "const t = performance.getEntriesByType('navigation')[0];"
            "return t.loadEventEnd - t.startTime;"
        )
        decoded = driver.execute_script(
            "return Array.from(document.images).every(i => i.complete && i.naturalWidth > 0);"
        )
    finally:
        driver.quit()
    print(f"{n} readings: report {size / 1e6:.2f} MB, loaded in {load_ms:.0f} ms")
    assert decoded and 0 < load_ms < 3000

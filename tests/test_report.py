"""fusion compare: the report's tables, figures and results.json agree; efficiency; NEES."""

from __future__ import annotations

import base64
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from fusion.cli import main
from fusion.estimators.registry import EstimatorSpec, SensorSubset
from fusion.evaluation import runners
from fusion.evaluation.montecarlo import nees_interval, nees_verdict, run_campaign
from fusion.evaluation.synthesis import LaserSetup, preset, simulate, write_simulated_set
from fusion.format import write_calibration_set
from tests.report_html import ReportParser, as_number, check_estimate_row, runs_of, same

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
TABLES = (
    "estimates",
    "bounds",
    "residuals",
    "truth-errors",
    "montecarlo",
    "rmse",
    "crlb",
    "efficiency",
)
ESTIMATORS = ("newton", "closed-form", "graph", "ekf")
SUBSETS = ("encoders", "laser", "all")


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """`fusion compare` on a set whose laser sees one reflector (laser alone is degenerate),
    and on the same set without its truth; 8 trials on the default local dask cluster."""
    folder = tmp_path_factory.mktemp("compare")
    config = replace(
        preset("paper-experiment"),
        laser=LaserSetup(reflectors=((0.12, 0.12, 0.02),), repeats=3),
    )
    with_truth = write_simulated_set(simulate(config), folder / "one-reflector.json")
    untruthed = folder / "no-truth.json"
    cs = simulate(config).calibration_set
    write_calibration_set(replace(cs, name="no-truth", truth=None), untruthed)
    out = folder / "report"
    argv = [
        "compare", str(with_truth), str(untruthed), "--report", str(out),
        "--estimators", ",".join(ESTIMATORS), "--sensors", ";".join(SUBSETS),
        "--trials", "8", "--seed", "4",
    ]  # fmt: skip
    code = main(argv)
    assert code == 0
    parser = ReportParser()
    parser.feed((out / "report.html").read_text(encoding="utf-8"))
    results = json.loads((out / "results.json").read_text(encoding="utf-8"))
    return out, parser, results


def test_the_report_files_are_written(report):
    out, _, results = report
    for name in ("report.html", "report.md", "results.json"):
        assert (out / name).stat().st_size > 1000, name
    for figure in results["figures"]:
        assert (out / figure["file"]).read_bytes().startswith(PNG_SIGNATURE)
    assert not list(out.glob(".*.tmp"))


def test_every_named_table_is_present_with_numbers(report):
    _, parser, results = report
    assert results["tables"] == list(TABLES)
    assert list(parser.tables) == list(TABLES)
    for name in TABLES:
        table = parser.tables[name]
        assert table["rows"], name
        assert all(len(row) == len(table["columns"]) for row in table["rows"]), name
        numbers = [as_number(c) for row in table["rows"] for c in row[3:]]
        assert sum(n is not None for n in numbers) >= 3, name


def test_every_figure_is_an_embedded_png(report):
    out, parser, results = report
    # Per set: convergence and run time; the set with a truth adds errors and ellipses.
    assert [f["kind"] for f in results["figures"]] == [
        "readings", "scene", "convergence", "runtime", "errors", "ellipses",
        "readings", "scene", "convergence", "runtime",
    ]  # fmt: skip
    assert len(parser.images) == len(results["figures"])
    by_id = dict(zip(parser.figure_ids, (i["src"] for i in parser.images), strict=True))
    for figure in results["figures"]:
        src = by_id["figure-" + figure["file"].replace(".png", "")]
        prefix = "data:image/png;base64,"
        assert src.startswith(prefix)
        data = base64.b64decode(src[len(prefix) :], validate=True)
        assert data.startswith(PNG_SIGNATURE)
        assert len(data) > 1000
        assert data == (out / figure["file"]).read_bytes()


def test_markdown_has_the_tables_and_links_the_figures(report):
    out, parser, results = report
    text = (out / "report.md").read_text(encoding="utf-8")
    for name, table in parser.tables.items():
        assert "| " + " | ".join(table["columns"]) + " |" in text, name
        assert "| " + " | ".join(table["rows"][0]) + " |" in text, name
    for figure in results["figures"]:
        assert f"]({figure['file']})" in text


def test_estimate_tables_match_results_json(report):
    _, parser, results = report
    rows = parser.tables["estimates"]["rows"]
    bounds = parser.tables["bounds"]["rows"]
    runs = list(runs_of(results))
    assert len(rows) == len(bounds) == len(runs) == 2 * len(ESTIMATORS) * len(SUBSETS)
    for row, bound, (entry, run) in zip(rows, bounds, runs, strict=True):
        check_estimate_row(row, bound, entry, run)


def test_residual_and_error_tables_match_results_json(report):
    _, parser, results = report
    expected = [
        (entry, run, sensor, stats)
        for entry, run in runs_of(results)
        for sensor, stats in run["residuals"].items()
    ]
    rows = parser.tables["residuals"]["rows"]
    assert len(rows) == len(expected)
    for row, (entry, run, sensor, stats) in zip(rows, expected, strict=True):
        assert row[:5] == [
            entry["name"], run["estimator"], run["sensors_requested"], sensor, str(stats["n"]),
        ]  # fmt: skip
        scale, unit = (1e3, "mm") if stats["unit"] == "m" else (1.0, "px")
        assert same(row[5], stats["rms"], scale) and row[6] == unit
    truth_runs = [(e, r) for e, r in runs_of(results) if e["has_truth"]]
    rows = parser.tables["truth-errors"]["rows"]
    assert len(rows) == len(truth_runs) == len(ESTIMATORS) * len(SUBSETS)
    for row, (_, run) in zip(rows, truth_runs, strict=True):
        error = run["error_vs_truth"]
        assert same(row[3], error and error["position_m"], 1e3)
        assert same(row[4], error and error["rotation_rad"], 1e3)


def test_monte_carlo_tables_match_results_json(report):
    _, parser, results = report
    entry = results["sets"][0]
    assert results["sets"][1]["montecarlo"] is None
    assert "no truth" in results["sets"][1]["montecarlo_note"]
    mc = entry["montecarlo"]
    assert mc["trials"] == 8 and mc["seed"] == 4 and mc["runner"] == "dask"
    summary = parser.tables["montecarlo"]["rows"]
    assert len(summary) == len(mc["runs"]) == len(ESTIMATORS) * len(SUBSETS)
    tables = {name: parser.tables[name]["rows"] for name in ("rmse", "crlb", "efficiency")}
    for k, run in enumerate(mc["runs"]):
        row = summary[k]
        assert row[:5] == [
            entry["name"], run["estimator"], run["sensors_requested"], run["status"], "8",
        ]  # fmt: skip
        if run["status"] != "ok":
            assert run["status"] == "degenerate" and run["sensors_requested"] == "laser"
            assert all(c == "—" for c in row[5:8])
            continue
        assert row[5] == str(run["failures"])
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
            cells = tables[name][k][3:]
            assert all(same(c, v, scale) for c, v in zip(cells, run[key], strict=True)), name
        # The per-axis numbers are what the trials say.
        errors = np.array([e for e in run["trial_errors"] if e is not None])
        np.testing.assert_allclose(run["rmse"], np.sqrt(np.mean(errors**2, axis=0)), rtol=1e-12)
        np.testing.assert_allclose(
            run["efficiency"], np.diag(run["crlb"]) / np.mean(errors**2, axis=0), rtol=1e-12
        )


def test_a_degenerate_subset_is_reported_not_raised(report):
    _, parser, results = report
    laser = [(e, r) for e, r in runs_of(results) if r["sensors_requested"] == "laser"]
    assert len(laser) == 2 * len(ESTIMATORS)
    for _, run in laser:
        assert run["status"] == "degenerate"
        assert "cannot determine" in run["message"] or "collinear" in run["message"]
        assert run["pose"] is None and run["covariance"] is None
    statuses = {row[2]: row[3] for row in parser.tables["estimates"]["rows"]}
    assert statuses["laser"] == "degenerate" and statuses["all"] == "ok"


# -- Monte Carlo efficiency and consistency -----------------------------------------------------


@pytest.fixture(scope="module")
def paper_set(paper_experiment):
    return paper_experiment.calibration_set


def test_graph_is_efficient_at_200_trials_on_the_paper_preset(paper_set):
    campaign = run_campaign(paper_set, [(EstimatorSpec("graph"), SensorSubset())], 200, seed=0)
    stats = campaign.statistics[0]
    assert stats.successes == 200
    assert np.all(stats.efficiency >= 0.8), stats.efficiency
    assert np.all(stats.efficiency <= 1.3), stats.efficiency  # the bound is a real bound
    assert stats.nees_verdict == "consistent", stats.mean_nees
    # Deterministic: the same seed gives the same numbers.
    again = run_campaign(paper_set, [(EstimatorSpec("graph"), SensorSubset())], 5, seed=0)
    np.testing.assert_array_equal(again.errors, campaign.errors[:5])


def test_the_unweighted_newton_baseline_is_not_efficient(paper_set):
    """The efficiency test above can fail: the paper's unweighted fit does."""
    campaign = run_campaign(paper_set, [(EstimatorSpec("newton"), SensorSubset())], 30, seed=0)
    assert np.min(campaign.statistics[0].efficiency) < 0.5


def test_nees_interval_is_the_chi_square_interval_of_the_mean():
    for n in (1, 10, 200):
        low, high = nees_interval(n)
        assert low == pytest.approx(chi2.ppf(0.025, 6 * n) / n, rel=1e-12)
        assert high == pytest.approx(chi2.ppf(0.975, 6 * n) / n, rel=1e-12)
        assert low < 6 < high
    assert (
        nees_interval(200)[1] - nees_interval(200)[0] < nees_interval(10)[1] - nees_interval(10)[0]
    )


def test_nees_verdict_logic():
    low, high = nees_interval(200)
    assert nees_verdict(6.0, 200) == "consistent"
    assert nees_verdict(low, 200) == nees_verdict(high, 200) == "consistent"
    assert nees_verdict(high + 1e-9, 200) == "optimistic"
    assert nees_verdict(low - 1e-9, 200) == "pessimistic"
    assert nees_verdict(7.0, 10) == "consistent"  # few trials: a wide interval
    assert nees_verdict(6.0, 0) == nees_verdict(float("nan"), 5) == "n/a"


def test_nees_verdict_on_drawn_chi_square_samples():
    rng = np.random.default_rng(0)
    draws = chi2.rvs(6, size=(50, 200), random_state=rng)
    verdicts = [nees_verdict(float(np.mean(d)), 200) for d in draws]
    # 95 % two-sided: of 50 honest campaigns, nearly all are consistent.
    assert verdicts.count("consistent") >= 45
    assert nees_verdict(float(np.mean(draws[0] * 1.3)), 200) == "optimistic"
    assert nees_verdict(float(np.mean(draws[0] * 0.7)), 200) == "pessimistic"


# -- the command's bad input ------------------------------------------------------------------


@pytest.fixture(scope="module")
def set_file(tmp_path_factory, paper_experiment) -> Path:
    folder = tmp_path_factory.mktemp("bad-input")
    return write_simulated_set(paper_experiment, folder / "set.json")


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--estimators", "kalman"], "unknown estimator"),
        (["--estimators", "newton:gnc"], "robust losses are options of the graph"),
        (["--estimators", "graph:tukey"], "unknown robust loss"),
        (["--sensors", "lidar"], "unknown sensor"),
        (["--sensors", "encoders;;camera"], "empty sensor subset"),
        (["--trials", "-1"], "--trials"),
        (["--seed", "-3", "--trials", "2"], "--seed"),
        (["--outliers", "1.5"], "--outliers"),
    ],
)
def test_bad_options_exit_2_with_one_line(set_file, tmp_path, capsys, extra, message):
    code = main(["compare", str(set_file), "--report", str(tmp_path / "r"), *extra])
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1, err
    assert err.startswith("fusion: error:") and message in err
    assert not (tmp_path / "r").exists()


def test_a_missing_set_exits_2(tmp_path, capsys):
    code = main(["compare", str(tmp_path / "nope.json"), "--report", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "nope.json" in err


def test_a_report_folder_that_is_a_file_exits_2(set_file, tmp_path, capsys):
    target = tmp_path / "file"
    target.write_text("x")
    code = main(["compare", str(set_file), "--report", str(target)])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "is a file" in err
    assert target.read_text() == "x"


def test_an_unreachable_scheduler_exits_2(set_file, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(runners, "SCHEDULER_TIMEOUT_S", 0.5)
    code = main(
        [
            "compare", str(set_file), "--report", str(tmp_path / "r"), "--estimators", "graph",
            "--trials", "2", "--scheduler", "tcp://127.0.0.1:9",
        ]
    )  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "cannot connect to the dask scheduler" in err


def test_compare_without_trials_needs_no_truth_and_no_cluster(set_file, tmp_path, capsys):
    out = tmp_path / "quick"
    code = main(["compare", str(set_file), "--report", str(out), "--estimators", "graph:gnc"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    results = json.loads((out / "results.json").read_text())
    assert results["sets"][0]["montecarlo"] is None
    assert results["sets"][0]["runs"][0]["estimator"] == "graph:gnc"
    assert "graph:gnc" in captured.out and "wrote" in captured.out


def test_the_html_report_escapes_what_it_shows():
    from fusion.report.document import render_html, render_markdown
    from fusion.report.figure_files import FigureFile
    from fusion.report.tables import Table

    table = Table("t", "A <b> title", "a & b", ("x<y",), (("<script>alert(1)</script>",),))
    figure = FigureFile("set1-a.png", 'fig "1"', "runtime", 0, b"\x89PNG")
    doc = {"fusion_version": "x", "estimators": ["graph"], "sensor_subsets": ["all"]}
    doc |= {"sets": [], "trials": 0}
    page = render_html(doc, [table], [figure])
    assert "<script>alert" not in page and "&lt;script&gt;alert(1)&lt;/script&gt;" in page
    assert "<th>x&lt;y</th>" in page and 'alt="fig &#34;1&#34;"' in page
    assert "data:image/png;base64,iVBORw==" in page
    markdown = render_markdown(doc, [table], [figure])
    assert "| <script>alert(1)</script> |" in markdown and '![fig "1"](set1-a.png)' in markdown


def test_fig6_3d_axes_share_one_scale_and_read_without_an_offset():
    """A path a few micrometres thick in y (the demo's circle) once gave an axis with an
    offset text over its label; now one scale for the three axes, no offset."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from fusion.replan.figures import equal_axes_3d

    fig = Figure()
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="3d")
    s = np.linspace(0, 2 * np.pi, 200)
    points = np.column_stack([75 * np.cos(s), 300 + 0.002 * np.sin(s), 155 + 75 * np.sin(s)])
    ax.plot(*points.T)
    equal_axes_3d(ax, points)
    fig.canvas.draw()
    spans = [np.ptp(ax.get_xlim()), np.ptp(ax.get_ylim()), np.ptp(ax.get_zlim())]
    np.testing.assert_allclose(spans, np.ptp(points, axis=0).max(), rtol=1e-12)
    assert [a.get_offset_text().get_text() for a in (ax.xaxis, ax.yaxis, ax.zaxis)] == [""] * 3

"""Tables, figures and the written report of a comparison (HTML, Markdown, JSON, PNG).

:func:`write_report` writes into one folder, each file atomically:

- ``report.html``: self-contained (CSS inline, figures as base64 PNG data URIs), opens
  offline;
- ``report.md``: the same tables, figures linked to the PNG files next to it;
- ``results.json``: the results document (schema in :mod:`fusion.report`);
- ``<set>-<kind>.png``: the figures; figures passed in (a replanned run's Fig. 5 and 6)
  where their ``file`` says, relative to the folder.

The HTML page opens with each set's headline (:mod:`fusion.report.headline`: the
recommended estimate, agreement, adequacy, cross-validation, identifiability, outliers,
a verdict) beside its per-reading residuals and its 3-D scene; then a table of contents,
the run's description (collapsed) and the tables, each figure beside the table it
explains. Tables longer than :data:`COLLAPSE_ROWS` show the fused subset's rows and hold
the rest in ``<details>``; runs that do not apply (status ``unavailable``) are left out,
said in one line under the tables.

The tables, their order and units: :mod:`fusion.report.tables`.
"""

from __future__ import annotations

import base64
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import jinja2
import numpy as np

from fusion.errors import OutputError
from fusion.estimators.verdict import VERDICT_RULES
from fusion.files import check_folder, write_bytes_atomic, write_json_atomic, write_text_atomic
from fusion.report.comparison import Comparison
from fusion.report.figure_files import FIGURE_SECTION, FigureFile, build_figures
from fusion.report.tables import MISSING, Table, build_tables, fixed

REPORT_FILES = ("report.html", "report.md", "results.json")


# -- headlines and navigation -----------------------------------------------------------------


@dataclass(frozen=True)
class Headline:
    """A set's headline as the page shows it (:mod:`fusion.report.headline`)."""

    id: str
    name: str
    verdict: str
    reasons: tuple[str, ...]
    rows: tuple[tuple[str, str], ...]
    values: dict[str, float | None]  # the numbers shown, by key (None: shown missing)


def headline_view(entry: dict[str, Any], index: int) -> Headline | None:
    """The rows of a set's headline: the estimate with 3 sigma (position [mm]; the ZYX
    angles [deg] with their own 3 sigma [deg]), agreement, adequacy per sensor,
    cross-validation, identifiability, outliers."""
    head = entry.get("headline")  # absent from documents written before it
    if head is None:
        return None
    position, rpy = head["pose"]["position_m"], head["pose"]["rpy_zyx_rad"]
    # The angles' own 3 sigma (absent from documents written before it; null at gimbal lock)
    # Both null when the verdict is "not determined": no interval holds.
    s_p = head["sigma3_position_m"] or [None] * 3
    s_rpy = head.get("sigma3_rpy_zyx_rad") or [None] * 3
    values = {f"position_mm_{a}": 1e3 * v for a, v in zip("xyz", position, strict=True)}
    values |= {
        f"sigma3_mm_{a}": None if v is None else 1e3 * v for a, v in zip("xyz", s_p, strict=True)
    }
    values |= {f"rpy_deg_{a}": np.rad2deg(v) for a, v in zip("φθψ", rpy, strict=True)}
    values |= {
        f"sigma3_deg_{a}": None if v is None else float(np.rad2deg(v))
        for a, v in zip("φθψ", s_rpy, strict=True)
    }
    rows = (
        ("Recommended", f"{head['estimator']} [{head['sensors_requested']}]: {head['why']}"),
        ("Position (planned frame, ± 3σ)", _position_text(position, s_p)),
        ("Orientation (rpy_zyx, ± 3σ of φ, θ, ψ)", _orientation_text(rpy, s_rpy)),
        ("Estimators agree", _agreement(head["agreement"]["estimators"])),
        ("Sensor subsets agree", _agreement(head["agreement"]["sensor_subsets"])),
        ("Model adequacy (χ²/dof, two-sided 1 %)", _adequacy_text(head["adequacy"])),
        ("Cross-validated accuracy", _cross_validated(head["cross_validation"])),
        ("Identifiability", "; ".join(head["identifiability"]) or "every parameter determined"),
        ("Outliers", _outliers_text(head["outliers"])),
        *((("Intervals", "; ".join(head["notes"])),) if head.get("notes") else ()),
    )
    verdict = VERDICT_TEXT.get(head["verdict"], head["verdict"])
    return Headline(
        f"headline-set{index + 1}",
        entry["name"],
        verdict,
        tuple(head["reasons"]),
        rows,
        values,
    )


def _position_text(position, sigma3) -> str:
    return "   ".join(
        f"{a} {fixed(p, scale=1e3, decimals=3)} ± {fixed(e, scale=1e3, decimals=3)} mm"
        for a, p, e in zip("xyz", position, sigma3, strict=True)
    )


def _orientation_text(rpy, sigma3) -> str:
    """``φ 21.77240° ± 0.00963°``: each ZYX angle beside its own 3 sigma, in degrees."""
    degrees = 180 / np.pi
    return "   ".join(
        f"{a} {fixed(r, scale=degrees, decimals=5)}° ± {fixed(e, scale=degrees, decimals=5)}°"
        for a, r, e in zip("φθψ", rpy, sigma3, strict=True)
    )


#: How the page says each verdict (:mod:`fusion.estimators.verdict`).
VERDICT_TEXT = {
    "use": "use this calibration",
    "check": "check before use",
    "not determined": "not determined",
}


def _adequacy_text(adequacy: dict) -> str:
    return "; ".join(_one_adequacy(sensor, a) for sensor, a in adequacy.items()) or MISSING


def _one_adequacy(sensor: str, test: dict) -> str:
    """``encoders ✓ 1.02``; ``laser ✗ 0.00 (noise overstated)``; ``tracker (noise
    estimated)``: the two-sided test at 1 %, or why it did not judge."""
    ratio = test.get("chi2_ratio")
    shown = f" {ratio:.2f}" if ratio is not None else ""
    if test["noise_estimated"]:
        return f"{sensor}{shown} (noise estimated: not tested)"
    if test.get("finding") == "not tested":
        return f"{sensor} (no degrees of freedom: not tested)"
    why = {"too large": " (residuals too large)", "too small": " (noise overstated)"}
    return f"{sensor} {'✓' if test['consistent'] else '✗'}{shown}{why.get(test.get('finding'), '')}"


def _outliers_text(outliers: list[int]) -> str:
    if not outliers:
        return "none"
    shown = ", ".join(f"#{i}" for i in outliers[:12])
    return f"{len(outliers)}: {shown}{' ...' if len(outliers) > 12 else ''}"


def _agreement(found: dict | None) -> str:
    if found is None:
        return "— (one run only)"
    mark = "✓" if found["sigma"] <= 3.0 else "✗"
    return f"{mark} largest difference {found['sigma']:.2f} σ ({found['with']})"


def _cross_validated(cv: dict | None) -> str:
    if cv is None:
        return "not run (fusion compare --cross-validate K, with pose-tracker readings)"
    return (
        f"held-out pose-tracker readings, {cv['folds']} folds: mean "
        f"{cv['position_mean_m'] * 1e3:.3f} mm, {np.rad2deg(cv['rotation_mean_rad']):.4f}°; "
        f"max {cv['position_max_m'] * 1e3:.3f} mm"
    )


def contents(headlines, tables: Sequence[Table], figures: Sequence[FigureFile]) -> list:
    """The table of contents: ``(anchor, text, depth)``."""
    entries = [(f"#{h.id}", f"{h.name}: {h.verdict}", 0) for h in headlines]
    entries += [(f"#section-{t.id}", t.title, 0) for t in tables]
    entries += [(f"#figure-{f.file.replace('.png', '')}", f.title, 1) for f in figures]
    return entries


# -- documents --------------------------------------------------------------------------------


def _run_description(doc: dict[str, Any]) -> list[str]:
    lines = [
        f"fusion {doc['fusion_version']}; estimators {', '.join(doc['estimators'])}; "
        f"sensor subsets {'; '.join(doc['sensor_subsets'])}.",
    ]
    if doc["trials"]:
        outliers = (
            f", {doc['outliers_fraction']:.0%} gross outliers injected"
            if doc["outliers_fraction"]
            else ""
        )
        lines.append(f"Monte Carlo: {doc['trials']} trials per set, seed {doc['seed']}{outliers}.")
    for entry in doc["sets"]:
        source = f" ({entry['source']})" if entry["source"] else ""
        note = f" {entry['montecarlo_note']}." if entry["montecarlo_note"] else ""
        truth = "with truth" if entry["has_truth"] else "without truth"
        lines.append(f"Set {entry['name']}{source}, {truth}.{note}")
    for run in doc.get("replanning") or []:
        lines.append(
            f"Replanning: {run['trajectory']} on {run['set']}, {run['method']} ({run['law']}), "
            f"base error from {run['estimator']}, {run['duration_s']:g} s at "
            f"{run['rate_hz']:g} Hz."
        )
    return lines


def _title(doc: dict[str, Any]) -> str:
    return "Estimator comparison" + (" and replanning" if doc.get("replanning") else "")


@cache
def _environment() -> jinja2.Environment:
    """The report templates (``fusion/report/templates``); HTML is autoescaped."""
    environment = jinja2.Environment(
        loader=jinja2.PackageLoader("fusion.report", "templates"),
        autoescape=jinja2.select_autoescape(enabled_extensions=("html.j2",)),
        trim_blocks=True,
        lstrip_blocks=True,
        keep_trailing_newline=True,
        undefined=jinja2.StrictUndefined,
    )
    environment.filters["base64"] = lambda data: base64.b64encode(data).decode("ascii")
    environment.filters["markdown_table"] = markdown_table
    return environment


def _render(template: str, doc: dict[str, Any], tables, figures) -> str:
    headlines = [h for i, e in enumerate(doc["sets"]) if (h := headline_view(e, i))]
    return (
        _environment()
        .get_template(template)
        .render(
            title=_title(doc),
            description=_run_description(doc),
            headlines=headlines,
            contents=contents(headlines, tables, figures),
            tables=tables,
            figures=figures,
            beside=_placed(figures, headlines, tables),
            verdict_rules=VERDICT_RULES,
        )
    )


def _placed(figures, headlines, tables) -> dict[str, list[FigureFile]]:
    """Each figure beside what it explains: its set's headline, or its table (``more``
    when that table is not in the report)."""
    places: dict[str, list[FigureFile]] = {h.id: [] for h in headlines}
    places |= {t.id: [] for t in tables}
    places["more"] = []
    for figure in figures:
        section = FIGURE_SECTION.get(figure.kind, "more")
        if section == "headline":
            section = f"headline-set{figure.set_index + 1}"
        places.setdefault(section if section in places else "more", []).append(figure)
    return places


def render_html(doc: dict[str, Any], tables: Sequence[Table], figures: Sequence[FigureFile]) -> str:
    """The self-contained HTML report (template ``report.html.j2``)."""
    return _render("report.html.j2", doc, tables, figures)


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|")


def markdown_table(table: Table) -> str:
    """One table in GitHub Markdown (a header row and the rows)."""
    lines = [
        "| " + " | ".join(_md_cell(c) for c in table.columns) + " |",
        "|" + "|".join("---" for _ in table.columns) + "|",
        *("| " + " | ".join(_md_cell(c) for c in row) + " |" for row in table.rows),
    ]
    return "\n".join(lines)


def render_markdown(
    doc: dict[str, Any], tables: Sequence[Table], figures: Sequence[FigureFile]
) -> str:
    """The Markdown report (template ``report.md.j2``); figures link to the PNG files."""
    return _render("report.md.j2", doc, tables, figures)


def write_report(
    comparison: Comparison,
    directory: str | Path,
    *,
    protected: Iterable[str | Path] = (),
    figures: Sequence[FigureFile] = (),
) -> list[Path]:
    """Write the report files and figures into ``directory`` (created); returns the paths.

    ``comparison.doc`` gains the ``figures`` and ``tables`` it is written with. ``figures``
    are more figures to write and embed after the comparison's own (their ``file``
    relative to ``directory``), e.g. a replanned run's
    (:func:`fusion.report.replanning.replanning_figures`).

    Raises:
        OutputError: ``directory`` is a file, a report file would replace one of
            ``protected`` (the input sets), or a file cannot be written.
    """
    directory = Path(directory)
    check_folder(directory, option="--report", what="the report folder")
    tables = build_tables(comparison.doc)
    figures = [*build_figures(comparison), *figures]
    targets = [directory / f.file for f in figures] + [directory / n for n in REPORT_FILES]
    inputs = {Path(p).resolve() for p in protected}
    for target in targets:
        if target.resolve() in inputs:
            raise OutputError(
                "the report would overwrite an input set",
                path="--report",
                value=str(target),
                expected="a report folder apart from the input sets",
            )
    doc = comparison.doc
    doc["tables"] = [t.id for t in tables]
    doc["figures"] = [
        {"file": f.file, "title": f.title, "kind": f.kind, "set": f.set_index} for f in figures
    ]
    for figure in figures:
        write_bytes_atomic(figure.png, directory / figure.file)
    write_json_atomic(doc, directory / "results.json")
    write_text_atomic(render_markdown(doc, tables, figures), directory / "report.md")
    write_text_atomic(render_html(doc, tables, figures), directory / "report.html")
    return targets


def text_summary(comparison: Comparison) -> str:
    """A few lines per set for the terminal: status, error vs truth, run time, the
    headline's verdict with its reasons, Monte Carlo."""
    lines = []
    for entry in comparison.doc["sets"]:
        lines.append(f"{entry['name']}:")
        for run in entry["runs"]:
            head = f"  {run['estimator']:<14} [{run['sensors_requested']}]"
            if run["pose"] is None:
                lines.append(f"{head} {run['status']}: {run['message']}")
                continue
            error = run["error_vs_truth"]
            vs_truth = ""
            if error:
                vs_truth = (
                    f", vs truth {error['position_m'] * 1e3:.4f} mm "
                    f"{error['rotation_rad'] * 1e3:.4f} mrad"
                )
            lines.append(
                f"{head} {run['status']}, {run['iterations']} it, "
                f"{run['elapsed_s'] * 1e3:.1f} ms{vs_truth}"
            )
            cv = run.get("cross_validation")
            if cv is not None:
                lines.append(
                    f"{' ' * len(head)} cross-validated ({cv['folds']} folds): held-out "
                    f"position mean {cv['position_mean_m'] * 1e3:.4f} mm, rotation mean "
                    f"{np.rad2deg(cv['rotation_mean_rad']):.4f} deg"
                )
        if entry.get("cross_validation_note"):
            lines.append(f"  cross-validation: {entry['cross_validation_note']}")
        head = entry.get("headline")
        if head is not None:
            lines.append(f"  verdict: {VERDICT_TEXT.get(head['verdict'], head['verdict'])}")
            lines += [f"    because {reason}" for reason in head["reasons"]]
            lines += [f"    note: {note}" for note in head.get("notes", [])]
        mc = entry["montecarlo"]
        if entry["montecarlo_note"]:
            lines.append(f"  Monte Carlo: {entry['montecarlo_note']}")
        if mc is None:
            continue
        lines.append(f"  Monte Carlo, {mc['trials']} trials (seed {mc['seed']}):")
        for run in mc["runs"]:
            head = f"    {run['estimator']:<14} [{run['sensors_requested']}]"
            if run["status"] != "ok":
                lines.append(f"{head} {run['status']}")
                continue
            efficiency = min((e for e in run["efficiency"] if e is not None), default=np.nan)
            lines.append(
                f"{head} efficiency min {efficiency:.3f}, mean NEES {run['mean_nees']:.2f} "
                f"({run['nees_verdict']}), {run['failures']} failures"
            )
    return "\n".join(lines)

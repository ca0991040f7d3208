"""The written report of a comparison: HTML and Markdown from the templates, JSON, PNG.

:func:`write_report` writes into one folder, each file atomically:

- ``report.html``: self-contained (the CSS of ``templates/report.css`` inline, figures as
  base64 PNG data URIs), opens offline;
- ``report.md``: the same tables, figures linked to the PNG files next to it;
- ``results.json``: the results document (schema in :mod:`fusion.report`);
- ``<set>-<kind>.png``: the figures; figures passed in (a replanned run's Fig. 5 and 6)
  where their ``file`` says, relative to the folder.

The HTML page opens with each set's headline (:mod:`fusion.evaluation.headline`: the
recommended estimate, agreement, adequacy, cross-validation, identifiability, outliers,
a verdict) beside its per-reading residuals and its 3-D scene; then a table of contents,
the run's description (collapsed) and the tables, each figure beside the table it
explains. Tables longer than :data:`~fusion.report.tables.COLLAPSE_ROWS` show the fused
subset's rows and hold the rest in ``<details>``; runs that do not apply (status
``unavailable``) are left out, said in one line under the tables.

The pieces come from :mod:`~fusion.report.tables` (the tables, their order and units),
:mod:`~fusion.report.figure_files` (the figures and where each stands) and
:mod:`~fusion.report.text` (the headline's rows); the templates are
``fusion/report/templates/report.html.j2`` and ``report.md.j2``.
"""

from __future__ import annotations

import base64
from collections.abc import Iterable, Sequence
from functools import cache
from pathlib import Path
from typing import Any

import jinja2

from fusion.errors import OutputError
from fusion.estimators.verdict import VERDICT_RULES
from fusion.evaluation.comparison import Comparison
from fusion.files import check_folder, write_bytes_atomic, write_json_atomic, write_text_atomic
from fusion.report.figure_files import FIGURE_SECTION, FigureFile, build_figures
from fusion.report.tables import Table, build_tables
from fusion.report.text import headline_view

REPORT_FILES = ("report.html", "report.md", "results.json")


def contents(headlines, tables: Sequence[Table], figures: Sequence[FigureFile]) -> list:
    """The table of contents: ``(anchor, text, depth)``."""
    entries = [(f"#{h.id}", f"{h.name}: {h.verdict}", 0) for h in headlines]
    entries += [(f"#section-{t.id}", t.title, 0) for t in tables]
    entries += [(f"#figure-{f.file.replace('.png', '')}", f.title, 1) for f in figures]
    return entries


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

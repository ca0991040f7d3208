"""Comparison reports: estimators x sensor subsets, Monte Carlo campaigns, figures.

``fusion compare`` (and :func:`compare_sets` + :func:`write_report`) estimates each
calibration set with every estimator on every sensor subset, optionally runs a Monte
Carlo campaign around the set's truth (:mod:`fusion.evaluation.montecarlo`: noise re-draw,
campaigns, CRLB, NEES, serial or on dask.distributed; the estimator specs and sensor subsets
are :mod:`fusion.estimators.registry`'s) and writes ``report.html`` (self-contained), ``report.md``,
``results.json`` and the figures (PNG) into one folder (:mod:`fusion.report.document`).
``fusion demo`` adds replanned runs to the same report (:mod:`fusion.report.replanning`).

Modules: :mod:`~fusion.evaluation.comparison` (the runs and the results document),
:mod:`~fusion.evaluation.headline` (a set's recommended estimate and verdict),
:mod:`~fusion.report.tables` (the tables as text), :mod:`~fusion.report.figures`
(the plots: matplotlib, Agg), :mod:`~fusion.report.figure_files` (the figures a report
places), :mod:`~fusion.report.text` (the headline's rows, the terminal's summary),
:mod:`~fusion.report.document` (HTML and Markdown from ``templates/``, the files
written), :mod:`~fusion.report.replanning` (replanned runs as entries and figures).

``results.json`` (format ``fusion-comparison``, version 2) is documented in
``docs/results-format.md``: every field, its units and frames, and what changed between
versions.
"""

from fusion.evaluation.comparison import Comparison, compare_sets
from fusion.report.document import markdown_table, write_report
from fusion.report.figure_files import build_figures
from fusion.report.replanning import replanning_entry, replanning_figures
from fusion.report.tables import build_tables
from fusion.report.text import text_summary

__all__ = [
    "Comparison",
    "build_figures",
    "build_tables",
    "compare_sets",
    "markdown_table",
    "replanning_entry",
    "replanning_figures",
    "text_summary",
    "write_report",
]

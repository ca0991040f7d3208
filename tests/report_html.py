"""Reading a generated HTML report back in tests: its tables, images and links."""

from __future__ import annotations

import math
from html.parser import HTMLParser


class ReportParser(HTMLParser):
    """Tables by id (column headers and rows of cell text), every <img>, every <figure> id,
    and any reference to an outside resource (the report must be self-contained)."""

    def __init__(self) -> None:
        super().__init__()
        self.tables: dict[str, dict[str, list]] = {}
        self.headlines: list[dict[str, list]] = []  # each set's headline table, in order
        self.images: list[dict[str, str]] = []
        self.figure_ids: list[str] = []
        self.external: list[tuple[str, str]] = []
        self._table: str | None = None
        self._row: list[str] | None = None
        self._cell: list[str] | None = None

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        for name in ("src", "href"):
            value = attrs.get(name) or ""
            if value and not value.startswith(("data:", "#")):
                self.external.append((tag, value))
        if tag == "table":
            # A collapsed table's full version (id "<id>-all") is the table; the headline's
            # has a class, not an id.
            if attrs.get("class") == "headline-table":
                self.headlines.append({"columns": [], "rows": []})
                self._table = f"headline-{len(self.headlines)}"
                self.tables[self._table] = self.headlines[-1]
            else:
                self._table = attrs["id"].removesuffix("-all")
                self.tables[self._table] = {"columns": [], "rows": []}
        elif tag == "tr" and self._table:
            self._row = []
        elif tag in ("td", "th") and self._row is not None:
            self._cell = []
        elif tag == "img":
            self.images.append(attrs)
        elif tag == "figure":
            self.figure_ids.append(attrs.get("id", ""))

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self._row.append("".join(self._cell).strip())
            self._cell = None
        elif tag == "tr" and self._row is not None:
            table = self.tables[self._table]
            if not table["columns"]:
                table["columns"] = self._row
            else:
                table["rows"].append(self._row)
            self._row = None
        elif tag == "table":
            if self._table and self._table.startswith("headline-"):
                del self.tables[self._table]  # kept in .headlines
            self._table = None


def as_number(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def same(cell: str, value: float | None, scale: float = 1.0) -> bool:
    """A table cell shows value * scale, to the digits it shows (fixed decimals: within
    half its last decimal; else 4+ significant digits), or the missing mark."""
    if value is None:
        return cell == "—"
    shown = as_number(cell)
    if shown is None:
        return False
    if "." in cell and "e" not in cell.lower():
        decimals = len(cell.split(".")[1])
        return abs(shown - value * scale) <= 0.5 * 10.0**-decimals * (1 + 1e-9)
    return math.isclose(shown, value * scale, rel_tol=1e-3, abs_tol=1e-12)


def runs_of(results: dict):
    """``(set entry, run)`` for every run of a results.json document, in table order
    (runs that do not apply are left out of the tables, said in one line under them)."""
    for entry in results["sets"]:
        for run in entry["runs"]:
            if run["status"] != "unavailable":
                yield entry, run


def check_estimate_row(row: list[str], bound: list[str], entry: dict, run: dict) -> None:
    """One row of the estimates table and of the bounds table against its results.json run."""
    assert row[:4] == [entry["name"], run["estimator"], run["sensors_requested"], run["status"]]
    assert bound[:3] == row[:3]
    pose = run["pose"]
    if pose is None:
        assert row[4:] == ["—"] * (len(row) - 4)
        return
    assert same(row[4], run["iterations"])
    assert same(row[5], run["elapsed_s"], 1e3)
    for i in range(3):
        assert same(row[6 + i], pose["position"][i], 1e3)
        assert same(row[9 + i], pose["rpy_zyx"][i], 180 / math.pi)
        assert same(bound[3 + i], run["sigma3_position_m"][i], 1e3)
        assert same(bound[6 + i], run["sigma3_rpy_zyx_rad"][i], 180 / math.pi)
        assert same(bound[9 + i], run["sigma3_rotation_rad"][i], 1e3)
    assert row[12] == str(len(run["outliers"]))

"""``regctl report``: the page, its numbers, its safety, its provenance.

One report on press2 (all four shipped designs, three short scenarios) is
built once per module and checked: the HTML parses, every figure it
references is a valid PNG, sampled table cells equal summary.json, the
recommendation names the best strategy by the stated metric (recomputed here
from the gains files and the comparison rows), the run rows equal
``regctl compare``'s, and a real browser renders it.  Smaller reports check
escaping, interruption and the refusal to replace a folder that is not a
report.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import math
import multiprocessing
import os
import random
import re
import shutil
import struct
import subprocess
import tempfile
import zlib
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, edit, embedded_text

from regctl import cli
from regctl.closedloop import HARRIS_SUFFIX, compare
from regctl.design.engine import controller_from_gains, load_gains
from regctl.design.spec import load_design
from regctl.plant import load_plant
from regctl.report import (
    MARKER,
    ReportError,
    ReportFolderError,
    ReportSettings,
    ScenarioRun,
    build_report,
    default_design_files,
    default_designs,
    pipeline,
)
from regctl.report import html as report_html

DESIGNS = [REPO / "designs" / f"{n}.toml" for n in ("pid", "smith", "lqr", "mpc")]
SCENARIOS = (ScenarioRun("steady", 20.0), ScenarioRun("tension-step", 20.0),
             ScenarioRun("tension-noise", 25.0))
VOID = {"meta", "img", "br", "hr", "link", "input", "col", "area", "base", "wbr", "source"}


#: Display unit named on the page -> factor from SI.
UNIT_SCALE = {"µm": 1e6, "mm": 1e3, "mm/s": 1e3, "ms": 1e3, "m/min": 60.0, "%": 100.0,
              "s": 1.0, "deg": 1.0, "Hz": 1.0, "repeats": 1.0, "m": 1.0, "N": 1.0}


class Page(HTMLParser):
    """Collects what the tests look at and checks that tags nest.

    Every ``data-src`` element becomes a cell with its text, its scale and
    the display unit the page states for it: the last ``[unit]`` of its
    column header, or a unit cell of its row (parameter tables).
    """

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self._rows = 0
        self._header: list[str] = []
        self._row: list[dict] = []  # cells of the current row: text, data-src cells
        self._col = -1
        self._th = False
        self.stack: list[str] = []
        self.errors: list[str] = []
        self.images: list[str] = []
        self.cells: list[dict] = []  # data-src elements: src, scale, text
        self.title = ""
        self.tags: list[tuple[str, dict]] = []
        self._cell: dict | None = None
        self._in_title = False
        self.text: list[str] = []
        self.sections: dict[str, list[str]] = {}
        self._section: str | None = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tags.append((tag, a))
        if tag == "table":
            self._rows, self._header = 0, []
        elif tag == "tr":
            self._row, self._col = [], -1
        elif tag in ("td", "th"):
            self._col += int(a.get("colspan", 1))
            self._th = tag == "th"
            if self._rows == 0 and tag == "th":
                self._header += [""] * (self._col + 1 - len(self._header))
            self._row.append({"text": "", "cells": [], "col": self._col})
        if tag == "img":
            self.images.append(a.get("src", ""))
        if "data-src" in a:
            self._cell = {"src": a["data-src"], "scale": float(a["data-scale"]), "text": ""}
        if tag == "title":
            self._in_title = True
        if tag == "section":
            self._section = a.get("id")
            self.sections[self._section or ""] = []
        if tag not in VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if tag in VOID:
            return
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"</{tag}> closes <{self.stack[-1] if self.stack else None}>")
            return
        self.stack.pop()
        if self._cell is not None and tag in ("td", "span"):
            col = self._row[-1]["col"] if self._row and "table" in self.stack else None
            self._cell["header"] = (self._header[col] if col is not None
                                    and col < len(self._header) else "")
            if self._row:
                self._row[-1]["cells"].append(self._cell)
            self.cells.append(self._cell)
            self._cell = None
        if tag == "table":
            self._row, self._header = [], []
        if tag == "tr":
            self._rows += 1
            texts = {c["text"].strip() for c in self._row if not c["cells"]}
            row_unit = next((t for t in texts if t in UNIT_SCALE), None)
            for c in self._row:
                for cell in c["cells"]:
                    cell["row_unit"] = row_unit
        if tag == "title":
            self._in_title = False
        if tag == "section":
            self._section = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell["text"] += data
        if self._row and self.stack and self.stack[-1] in ("td", "th", "b", "span", "code"):
            self._row[-1]["text"] += data
            if self._rows == 0 and self._th and self._header:
                self._header[self._row[-1]["col"]] += data
        if self._in_title:
            self.title += data
        self.text.append(data)
        if self._section:
            self.sections[self._section].append(data)


def parse(path: Path) -> Page:
    page = Page()
    page.feed(path.read_text(encoding="utf-8"))
    page.close()
    return page


def resolve(doc, pointer: str):
    node = doc
    for part in pointer.split("/")[1:]:
        part = part.replace("~1", "/").replace("~0", "~")
        node = node[int(part)] if isinstance(node, list) else node[part]
    return node


def png_size(path: Path) -> tuple[int, int]:
    """Width and height from a PNG's IHDR chunk, checking signature and CRC."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path.name}: not a PNG signature"
    length, kind = struct.unpack(">I4s", data[8:16])
    assert kind == b"IHDR" and length == 13, f"{path.name}: first chunk is not IHDR"
    body = data[16:29]
    (crc,) = struct.unpack(">I", data[29:33])
    assert zlib.crc32(kind + body) == crc, f"{path.name}: IHDR CRC mismatch"
    width, height, depth, colour, _, _, _ = struct.unpack(">IIBBBBB", body)
    assert depth in (1, 2, 4, 8, 16) and colour in (0, 2, 3, 4, 6)
    assert data[-12:-8] == b"\x00\x00\x00\x00" and data[-8:-4] == b"IEND", "no IEND"
    return width, height


# ----------------------------------------------------------------- fixture
@pytest.fixture(scope="module")
def report(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("report") / "press2"
    plant = load_plant("press2")
    specs = [load_design(f) for f in DESIGNS]
    build_report(plant, specs, out, settings=ReportSettings(
        scenarios=SCENARIOS, linear_duration=20.0, workers=2))
    return out, json.loads((out / "summary.json").read_text(encoding="utf-8"))


def test_report_folder_contents(report):
    out, summary = report
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted([MARKER, "figures", "gains", "index.html", "summary.json"])
    assert sorted(p.name for p in (out / "gains").iterdir()) == [
        "lqr.json", "mpc.json", "pid.json", "smith.json"]
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".press2.")]
    assert summary["plant"]["name"] == "press2"
    assert [s["name"] for s in summary["strategies"]] == ["pid", "smith", "lqr", "mpc"]


def test_html_parses_and_every_figure_is_a_png(report):
    out, _ = report
    page = parse(out / "index.html")
    assert page.errors == [] and page.stack == []
    assert page.title == "Registration control report: press2"
    assert len(page.images) >= 10  # loops of pid/smith at 4 speeds, linear, runs, comparison
    for src in page.images:
        assert not src.startswith(("/", "http:", "https:", "data:")) and ".." not in src
        w, h = png_size(out / src)
        assert w > 300 and h > 200, (src, w, h)
    # and nothing in figures/ that the page does not show
    assert sorted(f"figures/{p.name}" for p in (out / "figures").iterdir()) == sorted(
        page.images)


def _check_cell(summary: dict, cell: dict) -> None:
    value = resolve(summary, cell["src"])
    text = cell["text"].strip().replace("−", "-")
    if value is None or value == "nan":
        assert text == "–", cell
    elif value in ("inf", "-inf"):
        assert text == ("∞" if value == "inf" else "-∞"), cell
    else:
        assert float(text) == pytest.approx(float(value) * cell["scale"], rel=6e-3,
                                            abs=1e-12), cell


def test_sampled_cells_equal_summary_json(report):
    out, summary = report
    page = parse(out / "index.html")
    assert len(page.cells) > 300
    sample = random.Random(5).sample(page.cells, 150)
    # make sure the sample covers each kind of table
    for needle in ("/margins/", "/runs/", "/plant/delays/", "/comparison/ranking/",
                   "/comparison/harris/", "/gains/", "/speeds/", "/recommendation/"):
        sample += [c for c in page.cells if needle in c["src"]][:3]
        assert any(needle in c["src"] for c in sample), needle
    for cell in sample:
        _check_cell(summary, cell)


def test_every_number_is_shown_in_the_unit_the_page_names(report):
    out, summary = report
    page = parse(out / "index.html")
    checked = 0
    for cell in page.cells:
        units = re.findall(r"\[([^\]]+)\]", cell.get("header", ""))
        unit = units[-1] if units else cell.get("row_unit")
        if unit in UNIT_SCALE:
            assert cell["scale"] == UNIT_SCALE[unit], cell
            checked += 1
        _check_cell(summary, cell)
    assert checked > 0.4 * len(page.cells)  # the rest: counts, colours, Ms, gain margins


def _score_from_rows(summary: dict, name: str) -> float:
    vals = [r["rms_error"] for r in summary["comparison"]["rows"]
            if r["strategy"] == name and not r["scenario"].endswith(HARRIS_SUFFIX)]
    return float(np.mean(vals))


def test_recommendation_names_the_best_strategy_by_the_stated_metric(report):
    out, summary = report
    assert summary["comparison"]["metric"]["name"] == "mean RMS registration error"
    scores, eligible = {}, []
    for s in summary["strategies"]:
        name = s["name"]
        doc = json.loads((out / "gains" / f"{name}.json").read_text())
        scores[name] = _score_from_rows(summary, name)
        violations = sum(r["violations"] for r in summary["comparison"]["rows"]
                         if r["strategy"] == name)
        if doc["spec_met"] and violations == 0:
            eligible.append(name)
    assert eligible, "the shipped designs should qualify on press2"
    best = min(eligible, key=scores.get)
    rec = summary["comparison"]["recommendation"]
    assert rec["name"] == best
    assert rec["score"] == pytest.approx(scores[best], rel=1e-12)
    if len(eligible) > 1:
        second = sorted(eligible, key=scores.get)[1]
        assert rec["runner_up"] == second
        assert rec["margin"] == pytest.approx(scores[second] - scores[best], rel=1e-9)
    text = " ".join("".join(parse(out / "index.html").sections["recommendation"]).split())
    assert f"Use {best}." in text
    assert f"{1e6 * scores[best]:.3g}" in text or report_html.fmt(scores[best], 1e6) in text


def test_run_rows_equal_regctl_compare(report):
    """The report runs its simulations itself (it needs the traces); its rows
    must be those of closedloop.compare for the same job."""
    out, summary = report
    plant = load_plant("press2")
    doc = load_gains(out / "gains" / "pid.json")
    rows = compare(plant, {"pid": doc}, scenarios=("tension-step",), speeds=(1.0,),
                   duration=20.0, workers=1)
    theirs = [r for r in rows if r["strategy"] == "pid"]
    ours = [r for r in summary["comparison"]["rows"]
            if r["strategy"] == "pid" and r["scenario"] == "tension-step"]
    assert len(theirs) == len(ours) == 1
    for key, value in theirs[0].items():
        got = ours[0][key]
        if isinstance(value, float):
            assert float(got) == pytest.approx(value, rel=1e-9, abs=1e-15, nan_ok=True), key
        else:
            assert got == value, key


def test_plotted_loops_reproduce_the_design_margins(report):
    _, summary = report
    exposed = [s for s in summary["strategies"] if s["loop_exposed"]]
    assert {s["strategy"] for s in exposed} >= {"pid", "smith"}
    for s in exposed:
        assert s["loop_check"] < 1e-9, s["name"]
        assert all(sp["loop_figure"] for sp in s["speeds"])


def test_plotted_loops_and_margins_agree_with_python_control(report):
    """What the report plots (the loops of regctl.design.loops on its grid)
    equals the loop built independently from its gains files and the plant
    (tests/oracles.py), and every margin it states in summary.json equals
    python-control's: phase and delay margin and Ms to 0.1 %, gain margin to
    0.1 % for the per-unit designs and at most 4 % above for the coupled
    ones (their grid misses a crossing beside the blade's second harmonic:
    tests/test_independent_checks.py)."""
    import oracles

    from regctl.design.loops import loop_grid, plant_channels, strategy_loops
    from regctl.linearize import per_repeat_plant

    out, summary = report
    plant = load_plant("press2")
    checked = 0
    for s in summary["strategies"]:
        doc = load_gains(out / "gains" / f"{s['name']}.json")
        for i, entry in enumerate(doc["schedule"]):
            lp = per_repeat_plant(plant, entry["speed"])
            w = loop_grid(lp)
            plotted = strategy_loops(doc, i, lp, w, plant_channels(lp, w))
            mine = oracles.entry_loops(doc, i, lp, w)
            assert s["loop_exposed"] and plotted is not None
            for k, L in mine.items():
                assert np.max(np.abs(plotted[k] - L)) < 1e-8 * np.max(np.abs(L)), s["name"]
            modes = (oracles.observer_matrices(entry)[0],) if "K" in entry else ()
            wr = oracles.resolved_grid(lp.dt, lp.A, *modes)
            for k, L in oracles.entry_loops(doc, i, lp, wr).items():
                m = oracles.margins(L, wr)
                row = next(r for r in s["margins"]
                           if r["speed"] == entry["speed"] and r["unit"] == k)
                for key in ("phase_margin", "delay_margin", "ms"):
                    assert float(row[key]) == pytest.approx(m[key], rel=1e-3), (s["name"], key)
                gm = float(row["gain_margin"])
                if s["strategy"] in ("lqr", "mpc"):
                    assert 0.999 * m["gain_margin"] <= gm <= 1.04 * m["gain_margin"], s["name"]
                else:
                    assert gm == pytest.approx(m["gain_margin"], rel=1e-3), s["name"]
                checked += 1
    assert checked >= 4 * len(summary["strategies"])


def test_gains_files_load_into_controllers(report):
    out, _ = report
    plant = load_plant("press2")
    for name in ("pid", "smith", "lqr", "mpc"):
        ctrl = controller_from_gains(load_gains(out / "gains" / f"{name}.json"), plant)
        assert hasattr(ctrl, "step")


# ----------------------------------------------------------------- browser
def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def test_browser_renders_the_report(report, tmp_path):
    out, _ = report
    exe = _chromium()
    if exe is None:
        if os.environ.get("REGCTL_REQUIRE_BROWSER"):
            pytest.fail("chromium is required (REGCTL_REQUIRE_BROWSER) but not installed")
        pytest.skip("chromium not installed (.ci/run installs Debian's chromium)")
    from PIL import Image

    base = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
            "--no-first-run", "--disable-background-networking",
            "--disable-component-update", "--disable-sync"]
    url = (out / "index.html").resolve().as_uri()
    shot = tmp_path / "shot.png"
    r = subprocess.run([*base, f"--user-data-dir={tmp_path / 'profile1'}",
                        f"--screenshot={shot}", "--window-size=1200,1600", url],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and shot.is_file(), r.stderr[-2000:]
    img = np.asarray(Image.open(shot).convert("RGB"), dtype=float)
    assert img.shape[:2] == (1600, 1200)
    not_white = np.mean(np.any(img < 235, axis=2))
    assert not_white > 0.05, f"screenshot nearly blank ({100 * not_white:.1f} % ink)"
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50  # text, tables, header
    header = img[:60].mean(axis=(0, 1))  # the dark header band is drawn
    assert header.max() < 120, header
    dom = subprocess.run([*base, f"--user-data-dir={tmp_path / 'profile2'}", "--dump-dom",
                          url], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-2000:]
    assert "<title>Registration control report: press2</title>" in dom.stdout
    assert "Recommendation" in dom.stdout


# -------------------------------------------------- escaping and the command line
def _run_cli(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(list(argv))
    return code, out.getvalue(), err.getvalue()


def test_names_from_user_files_are_escaped(tmp_path, monkeypatch, plant_text):
    evil = "<script>alert(1)</script>"
    plant = tmp_path / "evil.toml"
    plant.write_text(edit(plant_text, ('name = "press2"', f'name = "{evil}"')),
                     encoding="utf-8")
    design = tmp_path / "d.toml"
    design.write_text(edit((REPO / "designs" / "pid.toml").read_text(),
                           ('name = "pid"', 'name = "<img src=x onerror=alert(2)>"'),
                           ('speeds = [0.6, 0.9, 1.2, 1.5]', "speeds = [1.0]")),
                      encoding="utf-8")
    monkeypatch.chdir(tmp_path)
    code, stdout, err = _run_cli("report", str(plant), "--designs", str(design),
                                 "--scenarios", "tension-step:6", "--workers", "1", "--pdf")
    assert code == 0, err
    folders = [p for p in (tmp_path / "reports").iterdir()]
    assert [p.name for p in folders] == ["script_alert_1_script"]  # no path tricks either
    text = (folders[0] / "index.html").read_text(encoding="utf-8")
    assert "<script" not in text.lower() and "<img src=x" not in text
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in text
    page = parse(folders[0] / "index.html")
    assert page.errors == []
    assert page.title == f"Registration control report: {evil}"
    assert all(tag != "script" and "onerror" not in attrs for tag, attrs in page.tags)
    assert (folders[0] / "report.pdf").read_bytes()[:5] == b"%PDF-"
    gains = sorted(p.name for p in (folders[0] / "gains").iterdir())
    assert gains == ["img_src_x_onerror_alert_2.json"]
    assert "recommended:" in stdout or "no strategy" in stdout


def test_cli_errors_are_one_line_and_cheap(tmp_path, monkeypatch):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    monkeypatch.setattr(pipeline.tasks, "design_task",
                        lambda *a: pytest.fail("work started despite the refusal"))
    code, _, err = _run_cli("report", "press2", "--out", str(mine), "--workers", "1")
    assert code == 1 and "is not a regctl report" in err and err.count("\n") == 1
    assert (mine / "notes.txt").read_text() == "keep me"
    code, _, err = _run_cli("report", "press2", "--scenarios", "stedy:5", "--workers", "1",
                            "--out", str(tmp_path / "x"))
    assert code == 1 and "did you mean 'steady'" in err
    code, _, err = _run_cli("report", "press2", "--scenarios", "steady:abc",
                            "--out", str(tmp_path / "x"))
    assert code == 1 and "NAME:SECONDS" in err
    code, _, err = _run_cli("report", "press2", "--speeds", "9", "--out", str(tmp_path / "x"))
    assert code == 1 and "outside the operating range" in err
    assert not (tmp_path / "x").exists()


# ------------------------------------------------------ refusal and interruption
def _small(out: Path, **kw):
    plant = load_plant("press2")
    spec = load_design(DESIGNS[0])
    settings = ReportSettings(scenarios=(ScenarioRun("tension-step", 5.0),),
                              linear_duration=5.0, **kw)
    return build_report(plant, [spec], out, settings=settings)


@pytest.mark.parametrize("kind", ["folder", "file", "symlink"])
def test_refuses_to_replace_what_is_not_a_report(tmp_path, kind):
    target = tmp_path / "target"
    if kind == "folder":
        target.mkdir()
        (target / "thesis.tex").write_text("years of work")
    elif kind == "file":
        target.write_text("a file")
    else:
        (tmp_path / "real").mkdir()
        target.symlink_to(tmp_path / "real")
    before = sorted(os.listdir(tmp_path))
    with pytest.raises(ReportFolderError):
        _small(target, workers=1)
    assert sorted(os.listdir(tmp_path)) == before
    if kind == "folder":
        assert (target / "thesis.tex").read_text() == "years of work"


def test_replaces_an_earlier_report(tmp_path):
    target = tmp_path / "rep"
    target.mkdir()
    (target / MARKER).write_text(json.dumps({"format": "regctl-report-1"}))
    (target / "index.html").write_text("old")
    _small(target, workers=1)
    assert (target / "index.html").read_text(encoding="utf-8").startswith("<!DOCTYPE html>")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep"]


def _no_leftovers(folder: Path, keep: list[str]) -> None:
    assert sorted(os.listdir(folder)) == sorted(keep)
    assert multiprocessing.active_children() == []


def test_interrupt_in_the_pipeline_leaves_no_report(tmp_path, monkeypatch):
    calls = []

    def interrupt(*args):
        calls.append(args)
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "_collect_run", interrupt)
    with pytest.raises(KeyboardInterrupt):
        _small(tmp_path / "rep", workers=2)  # workers running: the pool must be stopped
    assert calls, "the interrupt was not raised inside the pipeline"
    _no_leftovers(tmp_path, [])


def test_interrupt_while_writing_keeps_the_earlier_report(tmp_path, monkeypatch):
    target = tmp_path / "rep"
    target.mkdir()
    (target / MARKER).write_text(json.dumps({"format": "regctl-report-1"}))
    (target / "index.html").write_text("old")

    def interrupt(summary):
        raise KeyboardInterrupt

    monkeypatch.setattr(report_html, "render", interrupt)
    with pytest.raises(KeyboardInterrupt):
        _small(target, workers=1)
    _no_leftovers(tmp_path, ["rep"])
    assert (target / "index.html").read_text() == "old"


# ------------------------------------------------------------- settings
def test_bad_settings_are_refused():
    with pytest.raises(ReportError, match="positive number of seconds"):
        ScenarioRun("steady", -1.0)
    with pytest.raises(ReportError, match="workers"):
        ReportSettings(workers=0)
    with pytest.raises(ReportError, match="no scenarios"):
        ReportSettings(scenarios=())
    with pytest.raises(ReportError, match="more than once"):
        build_report(load_plant("press2"), [load_design(DESIGNS[0])] * 2,
                     Path(tempfile.gettempdir()) / "never-written")


def test_default_designs_are_found():
    files = default_design_files()
    assert [f.stem for f in files] == ["pid", "pid_crank_ff", "smith", "lqr", "mpc_plan", "lqr_mv"]
    assert all(f.is_file() for f in files)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_default_designs_are_named_as_shipped_not_by_install_path():
    specs = default_designs()
    names = ["pid", "pid_crank_ff", "smith", "lqr", "mpc_plan", "lqr_mv"]
    assert [s.source for s in specs] == [f"<embedded designs/{n}.toml>" for n in names]
    # the hash is of the shipped file's bytes (read here through the repository's copy)
    shipped = REPO / "regctl" / "data" / "designs"
    assert [s.sha256 for s in specs] == [_sha256(shipped / f"{n}.toml") for n in names]


def test_report_provenance_names_the_design_files_as_given(report):
    out, summary = report
    designs = summary["provenance"]["designs"]
    assert [d["source"] for d in designs] == [str(f) for f in DESIGNS]
    assert [d["sha256"] for d in designs] == [_sha256(f) for f in DESIGNS]
    for f in DESIGNS:
        gains = json.loads((out / "gains" / f"{f.stem}.json").read_text(encoding="utf-8"))
        assert gains["provenance"]["design_source"] == str(f)
        assert gains["provenance"]["design_sha256"] == _sha256(f)
    page = parse(out / "index.html")
    text = "".join(page.sections["provenance"])
    assert all(_sha256(f) in text for f in DESIGNS)


def test_design_provenance_is_the_name_typed_and_the_hash(tmp_path, monkeypatch):
    mine = tmp_path / "my designs"
    mine.mkdir()
    text = (REPO / "designs" / "pid.toml").read_text(encoding="utf-8")
    (mine / "pid.toml").write_text(text + "# a comment changes the hash, not the design\n",
                                   encoding="utf-8")
    monkeypatch.chdir(tmp_path)
    assert cli.main(["design", "./my designs/pid.toml", "--plant", "press2",
                     "--out", "g.json"]) == 0
    raw = (tmp_path / "g.json").read_text(encoding="utf-8")
    prov = json.loads(raw)["provenance"]
    assert prov["design_source"] == "./my designs/pid.toml"
    assert prov["design_sha256"] == _sha256(mine / "pid.toml")
    assert prov["design_sha256"] != _sha256(REPO / "designs" / "pid.toml")
    assert prov["plant_source"] == "<embedded press2>"
    assert str(tmp_path) not in raw
    assert not [k for k, v in prov.items() if k != "command" and str(REPO) in str(v)]


def test_the_page_speaks_of_the_checks_not_of_how_regctl_was_built(report):
    out, _ = report
    page = parse(out / "index.html")
    text = " ".join(page.text)
    assert not re.search(r"\bissues?\b", text, re.IGNORECASE), \
        re.search(r".{40}\bissues?\b.{40}", text, re.IGNORECASE)
    assert "Peak-error targets: tension step and speed ramp" in text


def test_default_scenario_durations_follow_the_press():
    from regctl.report import default_scenarios

    plant = load_plant("press8")
    runs = {r.name: r for r in default_scenarios(plant, 0.0378)}
    assert list(runs) == ["steady", "speed-ramp", "tension-step", "tension-noise", "splice",
                          "mark-dropout"]
    assert runs["steady"].duration == math.ceil(2 / 0.0378)  # two blade periods
    assert runs["tension-noise"].duration == 120.0  # the Harris index needs it all
    # the splice must have crossed the whole press before the run ends
    crossing = sum(plant.span_length(j) for j in range(1, plant.n_units)) / \
        plant.line.nominal_speed
    assert runs["splice"].duration >= 5.0 + crossing
    assert embedded_text("press8")  # the press the defaults were computed for exists

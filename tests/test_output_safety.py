"""Nothing of the user's is ever lost (issue 22, section 1, first two bullets).

Every command refuses an output that is one of its inputs and an existing
file regctl did not write, saying what it refused and why; a report folder
keeps the user's own files; ``compare`` does not overwrite a user's
``comparison.csv``.  The commands are called in-process; their refusals come
before any design or simulation work, so these tests are fast.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from conftest import REPO, embedded_text

from regctl.cli import main
from regctl.closedloop import write_comparison
from regctl.fileio import regctl_ownership
from regctl.report.output import MARKER, ReportFolderError, staged_folder

MEASURED = "t,v,T_0\n0.0,1.0,100.0\n"  #: a user's measured record


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def _one_line_error(code: int, err: str, *needles: str) -> None:
    assert code == 1, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in err, err


@pytest.fixture
def tiny_design(tmp_path) -> Path:
    """A PID design file with one grid speed (a design in about a second)."""
    path = tmp_path / "tiny.toml"
    path.write_text('[design]\nname = "tiny"\nstrategy = "pid"\nspeeds = [0.9]\n')
    return path


# ----------------------------------------------------------------- design
def test_design_refuses_to_write_over_its_plant_file(tmp_path, capsys, tiny_design):
    plant = tmp_path / "p2.toml"
    plant.write_text(embedded_text("press2"))
    code, _, err = run(capsys, "design", str(tiny_design), "--plant", str(plant),
                       "--out", str(plant))
    _one_line_error(code, err, f"--out {plant}", "input file")
    assert plant.read_text() == embedded_text("press2")


def test_design_refuses_to_write_over_its_design_file(tmp_path, capsys, tiny_design):
    text = tiny_design.read_text()
    code, _, err = run(capsys, "design", str(tiny_design), "--plant", "press2",
                       "--out", str(tiny_design))
    _one_line_error(code, err, "input file")
    assert tiny_design.read_text() == text


@pytest.mark.parametrize("name,content", [("measured.csv", MEASURED),
                                          ("settings.json", '{"mine": true}\n')])
def test_design_refuses_a_file_regctl_did_not_write(tmp_path, capsys, tiny_design, name,
                                                    content):
    target = tmp_path / name
    target.write_text(content)
    code, _, err = run(capsys, "design", str(tiny_design), "--plant", "press2",
                       "--out", str(target))
    _one_line_error(code, err, f"--out {target}: exists and", "replaces only files it wrote")
    assert target.read_text() == content


def test_design_replaces_its_own_gains_file(tmp_path, capsys, tiny_design):
    out = tmp_path / "gains.json"
    assert run(capsys, "design", str(tiny_design), "--plant", "press2", "--out", str(out))[0] == 0
    first = json.loads(out.read_text())
    code, _, err = run(capsys, "design", str(tiny_design), "--plant", "press2", "--out", str(out))
    assert code == 0, err
    assert json.loads(out.read_text())["format"] == first["format"] == "regctl-gains-1"


# ----------------------------------------------------------------- simulate
def test_simulate_refuses_a_users_measured_csv(tmp_path, capsys):
    out = tmp_path / "measured.csv"
    out.write_text(MEASURED)
    code, _, err = run(capsys, "simulate", "press2", "--duration", "0.5", "--out", str(out))
    _one_line_error(code, err, f"--out {out}: exists and regctl did not write it")
    assert out.read_text() == MEASURED
    assert sorted(os.listdir(tmp_path)) == ["measured.csv"]


def test_simulate_refuses_a_users_json_where_its_sidecar_goes(tmp_path, capsys):
    side = tmp_path / "run.json"
    side.write_text('{"notes": "mine"}\n')
    code, _, err = run(capsys, "simulate", "press2", "--duration", "0.5",
                       "--out", str(tmp_path / "run.csv"))
    _one_line_error(code, err, f"{side}: exists and it is not a JSON document regctl wrote")
    assert side.read_text() == '{"notes": "mine"}\n'


def test_simulate_replaces_its_own_output_but_not_an_edited_one(tmp_path, capsys):
    out = tmp_path / "run.csv"
    args = ("simulate", "press2", "--duration", "0.5", "--out", str(out))
    assert run(capsys, *args)[0] == 0
    assert run(capsys, *args)[0] == 0  # its own pair: replaced
    edited = out.read_text() + "9.99,1.0\n"
    out.write_text(edited)  # the user's edit makes it the user's
    code, _, err = run(capsys, *args)
    _one_line_error(code, err, "changed since regctl wrote it")
    assert out.read_text() == edited


def test_a_sidecar_of_an_older_regctl_vouches_for_its_csv(tmp_path):
    csv_path, side = tmp_path / "old.csv", tmp_path / "old.json"
    csv_path.write_text(MEASURED)
    side.write_text(json.dumps({"regctl_version": "0.0.1", "plant": "press2"}))
    assert regctl_ownership(csv_path, side) is None
    side.write_text(json.dumps({"plant": "press2"}))  # no marker: not regctl's
    assert regctl_ownership(csv_path, side) is not None


# ----------------------------------------------------------------- linearize
def test_linearize_refuses_a_users_json(tmp_path, capsys):
    out = tmp_path / "mine.json"
    out.write_text("[1, 2, 3]\n")
    code, _, err = run(capsys, "linearize", "press2", "--speeds", "0.9", "--out", str(out))
    _one_line_error(code, err, f"--out {out}: exists and it is not a JSON document")
    assert out.read_text() == "[1, 2, 3]\n"


# ----------------------------------------------------------------- compare
def test_compare_refuses_a_users_comparison_csv(tmp_path, capsys, tiny_design):
    folder = tmp_path / "cmp"
    folder.mkdir()
    mine = folder / "comparison.csv"
    mine.write_text("my,own,table\n1,2,3\n")
    code, _, err = run(capsys, "compare", "press2", "--designs", str(tiny_design),
                       "--scenarios", "steady", "--out", str(folder))
    _one_line_error(code, err, f"{mine}: exists and regctl did not write it")
    assert mine.read_text() == "my,own,table\n1,2,3\n"
    assert sorted(os.listdir(folder)) == ["comparison.csv"]


def test_compare_refuses_to_write_into_a_file(tmp_path, capsys, tiny_design):
    target = tmp_path / "cmp"
    target.write_text("not a folder\n")
    code, _, err = run(capsys, "compare", "press2", "--designs", str(tiny_design),
                       "--out", str(target))
    _one_line_error(code, err, "not a folder")


def test_a_written_comparison_is_regctls_and_an_edited_one_is_not(tmp_path):
    rows = [{"strategy": "open loop", "scenario": "steady", "speed": 0.9, "unit": 2,
             "seed": 0, "peak_error": 1e-5}]
    write_comparison(rows, tmp_path, {"plant": "press2"})
    side = tmp_path / "comparison.json"
    assert regctl_ownership(tmp_path / "comparison.csv", side) is None
    assert regctl_ownership(side) is None
    with open(tmp_path / "comparison.csv", "a") as f:
        f.write("my,extra,row\n")
    assert "changed since" in regctl_ownership(tmp_path / "comparison.csv", side)


# ----------------------------------------------------------------- export
@pytest.fixture(scope="module")
def pid_gains(tmp_path_factory) -> Path:
    from regctl.design import strategies  # noqa: F401
    from regctl.design.engine import design, write_gains
    from regctl.design.spec import parse_design
    from regctl.plant import load_plant

    spec = parse_design({"design": {"name": "pid", "strategy": "pid", "speeds": [0.9]}},
                        "<test>")
    folder = tmp_path_factory.mktemp("g")
    return write_gains(design(spec, load_plant("press2")), folder / "pid.json")


def test_export_refuses_a_users_file_and_replaces_its_own(tmp_path, capsys, pid_gains):
    args = ("export", str(pid_gains), "--format", "c", "--plant", "press2", "--out",
            str(tmp_path))
    assert run(capsys, *args)[0] == 0
    manifest = json.loads((tmp_path / ".regctl_pid.regctl-export.json").read_text())
    assert set(manifest["files"]) == {"regctl_pid.c", "regctl_pid.h"}
    assert run(capsys, *args)[0] == 0  # its own files: replaced
    h = tmp_path / "regctl_pid.h"
    h.write_text("/* my own header */\n")
    code, _, err = run(capsys, *args)
    _one_line_error(code, err, f"{h}: exists and it changed since regctl wrote it")
    assert h.read_text() == "/* my own header */\n"


def test_export_refuses_to_write_over_its_gains_file(tmp_path, capsys, pid_gains):
    """``--name`` chosen so that the header would land on the gains file."""
    gains = tmp_path / "regctl_x.h"
    gains.write_bytes(pid_gains.read_bytes())
    code, _, err = run(capsys, "export", str(gains), "--format", "c", "--plant", "press2",
                       "--name", "regctl_x", "--out", str(tmp_path))
    _one_line_error(code, err, "input file")
    assert gains.read_bytes() == pid_gains.read_bytes()


# ----------------------------------------------------------------- report folders
def _stage(out: Path, files: dict[str, str], notes: list[str] | None = None) -> None:
    with staged_folder(out, "press2", None if notes is None else notes.append) as tmp:
        for rel, text in files.items():
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            (tmp / rel).write_text(text)


def test_report_keeps_the_users_notes(tmp_path):
    out = tmp_path / "rep"
    _stage(out, {"index.html": "first", "gains/pid.json": "{}"})
    (out / "notes.txt").write_text("press 4 was noisy on Tuesday")
    (out / "gains" / "my_tuning.json").write_text('{"mine": 1}')
    notes: list[str] = []
    _stage(out, {"index.html": "second", "gains/pid.json": "{}"}, notes)
    assert (out / "index.html").read_text() == "second"
    assert (out / "notes.txt").read_text() == "press 4 was noisy on Tuesday"
    assert (out / "gains" / "my_tuning.json").read_text() == '{"mine": 1}'
    assert notes and "notes.txt" in notes[0] and "did not write" in notes[0]
    # a report file the new report no longer has is not carried over
    _stage(out, {"index.html": "third"})
    assert not (out / "gains" / "pid.json").exists()
    assert (out / "notes.txt").exists() and (out / "gains" / "my_tuning.json").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep"]


def test_report_refuses_a_folder_whose_user_file_it_would_replace(tmp_path):
    out = tmp_path / "rep"
    _stage(out, {"index.html": "first"})
    (out / "report.pdf").write_text("the user's own pdf")
    with pytest.raises(ReportFolderError, match=r"report\.pdf, which regctl did not write"):
        _stage(out, {"index.html": "second", "report.pdf": "regctl's pdf"})
    assert (out / "report.pdf").read_text() == "the user's own pdf"
    assert (out / "index.html").read_text() == "first"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep"]


def test_an_older_report_keeps_the_users_files_too(tmp_path):
    """A marker without a file list (regctl before issue 22)."""
    out = tmp_path / "rep"
    (out / "figures").mkdir(parents=True)
    (out / MARKER).write_text(json.dumps({"format": "regctl-report-1"}))
    (out / "index.html").write_text("old")
    (out / "figures" / "old.png").write_text("png")
    (out / "notes.txt").write_text("mine")
    _stage(out, {"index.html": "new"})
    assert (out / "notes.txt").read_text() == "mine"
    assert not (out / "figures" / "old.png").exists()


def test_report_cli_keeps_notes_in_a_real_report(tmp_path, capsys):
    """Through ``regctl report`` (one design, one short scenario)."""
    out = tmp_path / "rep"
    args = ("report", "press2", "--designs", str(REPO / "designs" / "pid.toml"),
            "--scenarios", "tension-step:3", "--workers", "1", "--out", str(out))
    code, _, err = run(capsys, *args)
    assert code == 0, err
    (out / "notes.txt").write_text("keep me")
    code, _, err = run(capsys, *args)
    assert code == 0, err
    assert (out / "notes.txt").read_text() == "keep me"
    assert "kept 1 file" in err and "notes.txt" in err
    assert "notes.txt" not in json.loads((out / MARKER).read_text())["files"]

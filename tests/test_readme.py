"""The README is true: its tour runs as written, its command table is ``regctl --help``'s.

The tour's commands are read from the README (the fenced block after "## A
five-minute tour"), not copied here, and run one by one as separate processes
in a temporary folder holding only the checkout's ``designs/``, as a reader
would run them from the checkout's root.  Each must exit 0 and write what the
README says it writes.
"""

from __future__ import annotations

import re
import resource
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO

from regctl import cli

README = REPO / "README.md"


def _section(text: str, heading: str) -> str:
    m = re.search(rf"^## {re.escape(heading)}\n(.*?)(?=^## |\Z)", text, re.M | re.S)
    assert m, f"README has no section '## {heading}'"
    return m.group(1)


def tour_commands() -> list[str]:
    """The command lines of the README's tour block."""
    body = _section(README.read_text(encoding="utf-8"), "A five-minute tour")
    blocks = re.findall(r"^```sh\n(.*?)^```", body, re.M | re.S)
    assert len(blocks) == 1, "the tour should have exactly one sh block"
    return [ln.strip() for ln in blocks[0].splitlines() if ln.strip()]


def table_commands() -> list[str]:
    """The subcommands of the README's command table, in its order."""
    body = _section(README.read_text(encoding="utf-8"), "Commands")
    return re.findall(r"^\| `regctl ([\w-]+)[^`]*` \|", body, re.M)


def help_commands() -> list[str]:
    """The subcommands ``regctl --help`` lists, from the parser itself."""
    ap = cli.build_parser()
    sub = next(a for a in ap._actions if a.dest == "command")
    return list(sub.choices)


def _regctl() -> list[str]:
    """How to call ``regctl`` here: the console script beside this Python, else the module."""
    script = Path(sys.executable).with_name("regctl")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "regctl.cli"]


def test_readme_starts_with_the_two_set_up_commands():
    text = README.read_text(encoding="utf-8")
    first = re.search(r"```sh\n(.*?)```", text, re.S).group(1).splitlines()
    assert first == [
        "python3 -m venv .venv && .venv/bin/pip install . && .venv/bin/regctl report",
        "python3 -m venv .venv && .venv/bin/pip install -q '.[test]' && "
        ".venv/bin/python -m pytest -q"]
    assert text.index("```sh") < text.index("## ")  # before anything else
    ci = (REPO / ".ci" / "run").read_text(encoding="utf-8")
    assert first[1] in ci.splitlines()  # .ci/run runs the second, as written


def test_readme_is_short():
    assert len(README.read_text(encoding="utf-8").splitlines()) <= 200


def test_command_table_matches_regctl_help(capsys):
    table = table_commands()
    assert len(table) == len(set(table)), table
    assert sorted(table) == sorted(help_commands())
    # and --help itself, as printed, lists the same
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    printed = capsys.readouterr().out
    listed = re.findall(r"^ {4}([\w-]+)", printed, re.M)
    assert sorted(listed) == sorted(table)


def test_readme_links_resolve():
    text = README.read_text(encoding="utf-8")
    targets = re.findall(r"\]\(([^)#\s]+)", text)
    assert any(t.startswith("docs/") for t in targets)
    for t in targets:
        assert (REPO / t).is_file(), f"README links to {t}, which does not exist"


def test_tour_commands_are_all_regctl_and_cover_the_tour():
    cmds = tour_commands()
    assert all(c.startswith("regctl ") for c in cmds), cmds
    used = {shlex.split(c)[1] for c in cmds}
    assert {"simulate", "design", "compare", "report", "diagnose", "export"} <= used
    assert used <= set(help_commands())


def test_the_tour_runs_as_written(tmp_path):
    shutil.copytree(REPO / "designs", tmp_path / "designs")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    for line in tour_commands():
        argv = shlex.split(line)
        done = subprocess.run([*_regctl(), *argv[1:]], cwd=tmp_path, capture_output=True,
                              text=True, timeout=600)
        assert done.returncode == 0, f"{line}\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}"
        assert "Traceback" not in done.stderr, line
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    print(f"the tour took {cpu:.1f} s CPU")
    tour = tmp_path / "tour"
    # what the README says each step writes
    for rel in ["open-loop.csv", "open-loop.json", "gains-lqr.json", "closed-loop.csv",
                "closed-loop.json", "compare/comparison.csv", "compare/comparison.json",
                "report/index.html", "report/summary.json", "report/gains/lqr.json",
                "report/figures/comparison.png", "measured.csv", "measured.truth.json",
                "diagnosis/diagnosis.json", "diagnosis/plant_updated.toml",
                "diagnosis/index.html", "plc/regctl_lqr.st"]:
        assert (tour / rel).is_file(), rel
    st = (tour / "plc" / "regctl_lqr.st").read_text(encoding="utf-8")
    assert re.search(r"^FUNCTION_BLOCK regctl_lqr$", st, re.M | re.I)  # ST is case-blind


def test_the_readme_picture_is_a_report_figure():
    text = README.read_text(encoding="utf-8")
    pics = re.findall(r"!\[[^\]]*\]\(([^)]+\.png)\)", text)
    assert pics, "the README shows no picture of the report"
    for p in pics:
        data = (REPO / p).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", p

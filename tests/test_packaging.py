"""The installed package must carry every subpackage and the data files."""

from __future__ import annotations

import tomllib
from pathlib import Path

from setuptools import find_packages

ROOT = Path(__file__).resolve().parents[1]


def test_every_subpackage_and_data_file_is_shipped():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    if "packages" in cfg and isinstance(cfg["packages"], list):
        shipped = set(cfg["packages"])
    else:
        shipped = set(find_packages(where=str(ROOT), **cfg["packages"]["find"]))
    on_disk = {".".join(p.relative_to(ROOT).parts[:-1])
               for p in (ROOT / "regctl").rglob("__init__.py")}
    assert on_disk <= shipped, f"not shipped: {sorted(on_disk - shipped)}"
    data = cfg["package-data"]["regctl.data"]
    for f in (ROOT / "regctl" / "data").rglob("*.toml"):
        rel = f.relative_to(ROOT / "regctl" / "data").as_posix()
        assert any(Path(rel).match(pattern) for pattern in data), rel

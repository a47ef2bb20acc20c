"""``regctl simulate --out FILE.parquet``: the CSV's table at full precision."""

from __future__ import annotations

import csv
import hashlib
import json
import math

import pyarrow.parquet as pq

from regctl.cli import main


def test_parquet_holds_the_csv_table(tmp_path):
    args = ["simulate", "press2", "--scenario", "mark-dropout", "--duration", "3", "--seed",
            "4"]
    assert main([*args, "--out", str(tmp_path / "a.csv")]) == 0
    assert main([*args, "--out", str(tmp_path / "a.parquet")]) == 0
    table = pq.read_table(tmp_path / "a.parquet")
    with open(tmp_path / "a.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert table.column_names == rows[0]
    assert table.num_rows == len(rows) - 1
    cols = table.to_pydict()
    empty = 0
    for i, name in enumerate(rows[0]):
        digits = 12 if name == "t" else 10
        for r, x in zip(rows[1:], cols[name], strict=True):
            if r[i] == "":
                assert math.isnan(x)
                empty += 1
            else:
                assert float(r[i]) == float(f"{x:.{digits}g}"), (name, r[i], x)
    assert empty > 0  # the marks between samples
    side = json.loads((tmp_path / "a.json").read_text())
    digest = hashlib.sha256((tmp_path / "a.parquet").read_bytes()).hexdigest()
    assert side["files"] == {"a.parquet": digest} and side["seed"] == 4
    # regctl's own pair is replaced on a re-run; a file it did not write is not
    assert main([*args, "--out", str(tmp_path / "a.parquet")]) == 0
    (tmp_path / "b.parquet").write_bytes(b"mine")
    assert main([*args, "--out", str(tmp_path / "b.parquet")]) == 1
    assert (tmp_path / "b.parquet").read_bytes() == b"mine"

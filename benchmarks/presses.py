"""Presses of any size for benchmarks: press8's units on a longer line shaft."""

from __future__ import annotations

import re
import tempfile
from importlib import resources
from pathlib import Path

from regctl.plant import Plant, load_plant


def line_press(n: int) -> Plant:
    """An ``n``-unit press with press8's parameters.

    The motor sits in the middle of the line shaft; units 1..n/2 hang on the
    left branch (unit n/2 next to the motor), the rest on the right branch.
    """
    text = resources.files("regctl.data").joinpath("press8.toml").read_text()
    head, rest = text.split("\n[[units]]\nnumber = 1", 1)
    tail = rest[rest.index("[effects.doctor_blade]"):]
    half = n // 2
    units = []
    for k in range(1, n + 1):
        if k <= half:
            parent = 0 if k == half else k + 1
        else:
            parent = 0 if k == half + 1 else k - 1
        units.append(f"[[units]]\nnumber = {k}\nlabel = \"u{k}\"\nparent = {parent}\n"
                     f"crank_phase = {(0.7 * k) % 6.28:.3f}\n")
    body = head + "\n" + "".join(units) + "\n" + tail
    body = re.sub(r'name = "press8"', f'name = "line{n}"', body, count=1)
    body = re.sub(r"units = \[3\]", "units = [2]", body)
    folder = Path(tempfile.mkdtemp(prefix="regctl_bench_"))
    path = folder / f"line{n}.toml"
    path.write_text(body)
    return load_plant(path)

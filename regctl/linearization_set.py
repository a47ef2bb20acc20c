"""Linear plants on a speed grid and their file (``regctl linearize``).

:func:`linearize_speeds` linearises a press at every speed of a grid
(:mod:`regctl.linearize` does one speed); :class:`LinearizationSet` holds the
plants, writes them atomically as JSON (:meth:`LinearizationSet.to_json`)
and :func:`load_linearization` reads such a file back into the same objects.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from . import __version__
from .delays import DelayChannel, DelaySystem, Realization
from .fileio import atomic_write_text, read_json_document
from .linearize import (
    SIGNAL_UNITS,
    BladeDisturbance,
    LinearizeError,
    Linearizer,
    LinearOperatingPoint,
    LinearPlant,
    UnitDelays,
)
from .plant import Plant

FILE_FORMAT = "regctl.linearization"
#: 2: v_line ramps at a_line over a sample (DelaySystem.ramps); 3: sampled
#: plants have the commands' rate partners udot_k (u_k ramps at them too)
FILE_VERSION = 3


@dataclass(frozen=True, eq=False)
class LinearizationSet:
    """Linear plants of one press on a speed grid (for gain scheduling).

    Attributes
    ----------
    plant : dict[str, str]
        Name, source, sha256 and fingerprint of the plant file.
    options : dict[str, Any]
        ``ts``, ``per_repeat``, ``pade``, ``crank_phases``.
    discrete, pade : tuple[LinearPlant, ...]
        Per speed (empty when not requested).
    """

    plant: dict[str, str]
    options: dict[str, Any]
    discrete: tuple[LinearPlant, ...]
    pade: tuple[LinearPlant, ...]

    @property
    def speeds(self) -> tuple[float, ...]:
        src = self.discrete or self.pade
        return tuple(p.speed for p in src)

    def at(self, speed: float, method: str = "discrete") -> LinearPlant:
        """The plant linearised nearest to ``speed`` [m/s]."""
        plants = {"discrete": self.discrete, "pade": self.pade}.get(method)
        if not plants:
            have = [k for k, v in (("discrete", self.discrete), ("pade", self.pade)) if v]
            raise LinearizeError(f"no {method!r} plants in this set (it has {have}); "
                                 "method is 'discrete' or 'pade'")
        return min(plants, key=lambda p: abs(p.speed - speed))

    def to_json(self, path: str | Path) -> Path:
        """Write every speed's plant to ``path`` atomically (temp file + rename)."""
        path = Path(path)
        doc = {"format": FILE_FORMAT, "version": FILE_VERSION, "regctl_version": __version__,
               "plant": self.plant, "options": self.options, "units": SIGNAL_UNITS,
               "speeds": []}
        for i, v in enumerate(self.speeds):
            first = (self.discrete or self.pade)[i]
            entry = {"speed": v, "operating_point": _op_to_dict(first.operating_point),
                     "delays_s": [{"unit": d.unit, "tau1": d.tau1, "tau2": d.tau2,
                                   "onset": d.onset} for d in first.delays],
                     "blade_disturbance": first.blade.to_dict(),
                     "exact": _system_to_dict(first.exact)}
            if self.discrete:
                lp = self.discrete[i]
                entry["discrete"] = {"dt": lp.dt, "per_repeat": lp.per_repeat,
                                     "delays_samples": [{"unit": d.unit,
                                                         "tau1": d.tau1_samples,
                                                         "tau2": d.tau2_samples}
                                                        for d in lp.delays],
                                     **_real_to_dict(lp.realization)}
            if self.pade:
                lp = self.pade[i]
                entry["pade"] = {"order": lp.pade_order, **_real_to_dict(lp.realization)}
            doc["speeds"].append(entry)
        text = json.dumps(doc, allow_nan=False, separators=(",", ":"))
        atomic_write_text(path, text + "\n")
        return path


def linearize_speeds(plant: Plant, speeds: Iterable[float], *, ts: float | None = None,
                     per_repeat: bool = False, pade: int | None = None,
                     crank_phases: int = 8) -> LinearizationSet:
    """Linearise ``plant`` at every speed of ``speeds`` [m/s].

    At least one of ``ts`` / ``per_repeat`` (discrete) and ``pade``
    (continuous) must be given; with both, each speed gets both plants.
    Every speed is validated (range, sample period) before the first trim.

    Returns
    -------
    LinearizationSet
    """
    speeds = [float(v) for v in speeds]
    if not speeds:
        raise LinearizeError("no speeds given; list at least one line speed in m/s")
    if ts is not None and per_repeat:
        raise LinearizeError("give either a sample period ts or per_repeat=True, not both")
    if ts is None and not per_repeat and pade is None:
        raise LinearizeError("nothing to build: give ts=SECONDS or per_repeat=True "
                             "(discrete) and/or pade=ORDER (continuous)")
    if len(set(speeds)) != len(speeds):
        raise LinearizeError(f"speeds {speeds}: each speed may appear only once")
    for v in speeds:
        plant.check_speed(v, "linearisation speed")
    lin = Linearizer(plant, crank_phases=crank_phases)
    disc, pads = [], []
    for v in speeds:
        ex = lin.exact_plant(v)
        if ts is not None or per_repeat:
            disc.append(lin.realize(ex, ts=ts, per_repeat=per_repeat))
        if pade is not None:
            pads.append(lin.realize(ex, pade=pade))
    meta = {"name": plant.name, "source": plant.source, "sha256": plant.text_hash,
            "fingerprint": plant.fingerprint()}
    opts = {"ts": ts, "per_repeat": bool(per_repeat), "pade": pade,
            "crank_phases": lin.crank_phases}
    return LinearizationSet(meta, opts, tuple(disc), tuple(pads))


def load_linearization(path: str | Path) -> LinearizationSet:
    """Read a file written by :meth:`LinearizationSet.to_json` back into the
    same objects.

    Raises
    ------
    LinearizeError
        Missing file, not JSON, or not a regctl linearisation file.
    """
    doc = read_json_document(path, kind="linearisation file", fmt=FILE_FORMAT,
                             writer="regctl linearize", error=LinearizeError)
    if doc.get("version") != FILE_VERSION:
        raise LinearizeError(f"{path}: file version {doc.get('version')!r} is not supported "
                             f"(this regctl reads version {FILE_VERSION}); re-run "
                             "'regctl linearize'")
    try:
        disc, pads = [], []
        name = doc["plant"]["name"]
        for e in doc["speeds"]:
            system = _system_from_dict(e["exact"])
            op = _op_from_dict(e["operating_point"])
            blade = BladeDisturbance.from_dict(e["blade_disturbance"])
            # files before the kinematic compensator knew eq 1 only: onset tau2
            base = tuple(UnitDelays(d["unit"], d["tau1"], d["tau2"],
                                    onset=d.get("onset", d["tau2"])) for d in e["delays_s"])
            if "discrete" in e:
                dd = e["discrete"]
                samples = {d["unit"]: d for d in dd["delays_samples"]}
                ds = tuple(UnitDelays(d.unit, d.tau1, d.tau2, samples[d.unit]["tau1"],
                                      samples[d.unit]["tau2"], d.onset) for d in base)
                disc.append(LinearPlant(name, e["speed"], "discrete", dd["dt"],
                                        dd["per_repeat"], None, _real_from_dict(dd, dd["dt"]),
                                        system.inputs, system.outputs, ds, op, system, blade))
            if "pade" in e:
                pd = e["pade"]
                pads.append(LinearPlant(name, e["speed"], "pade", 0.0, False, pd["order"],
                                        _real_from_dict(pd, 0.0), system.inputs,
                                        system.outputs, base, op, system, blade))
        return LinearizationSet(doc["plant"], doc["options"], tuple(disc), tuple(pads))
    except (KeyError, TypeError, ValueError) as err:
        raise LinearizeError(f"{path}: malformed linearisation file ({type(err).__name__}: "
                             f"{err}); re-run 'regctl linearize'") from err


# -- serialisation helpers ---------------------------------------------------
def _sparse_to_dict(M: sp.csr_array) -> dict:
    C = sp.coo_array(M)
    return {"shape": list(C.shape), "row": C.row.tolist(), "col": C.col.tolist(),
            "data": C.data.tolist()}


def _sparse_from_dict(d: dict) -> sp.csr_array:
    shape = tuple(int(s) for s in d["shape"])
    return sp.coo_array((np.asarray(d["data"], float),
                         (np.asarray(d["row"], int), np.asarray(d["col"], int))),
                        shape=shape).tocsr()


def _real_to_dict(R: Realization) -> dict:
    return {"states": list(R.states), "A": _sparse_to_dict(R.A), "B": _sparse_to_dict(R.B),
            "C": _sparse_to_dict(R.C), "D": _sparse_to_dict(R.D)}


def _real_from_dict(d: dict, dt: float) -> Realization:
    return Realization(_sparse_from_dict(d["A"]), _sparse_from_dict(d["B"]),
                       _sparse_from_dict(d["C"]), _sparse_from_dict(d["D"]), float(dt),
                       tuple(d["states"]))


def _system_to_dict(s: DelaySystem) -> dict:
    return {"states": list(s.states), "inputs": list(s.inputs), "outputs": list(s.outputs),
            "A": s.A.tolist(), "B": s.B.tolist(), "C": s.C.tolist(), "D": s.D.tolist(),
            "channels": [{"name": c.name, "kind": c.kind, "tau": c.tau, "output": c.output,
                          "c": c.c.tolist(), "d": c.d.tolist()} for c in s.channels],
            "ramps": [list(r) for r in s.ramps]}


def _system_from_dict(d: dict) -> DelaySystem:
    n, m, p = len(d["states"]), len(d["inputs"]), len(d["outputs"])
    chans = tuple(DelayChannel(c["name"], c["kind"], float(c["tau"]), int(c["output"]),
                               np.asarray(c["c"], float), np.asarray(c["d"], float))
                  for c in d["channels"])
    return DelaySystem(np.asarray(d["A"], float).reshape(n, n),
                       np.asarray(d["B"], float).reshape(n, m),
                       np.asarray(d["C"], float).reshape(p, n),
                       np.asarray(d["D"], float).reshape(p, m),
                       chans, tuple(d["states"]), tuple(d["inputs"]), tuple(d["outputs"]),
                       tuple((int(a), int(b)) for a, b in d["ramps"]))


def _op_to_dict(op: LinearOperatingPoint) -> dict:
    return {"speed": op.speed, "states": op.states, "inputs": op.inputs,
            "outputs": op.outputs, "crank_phases": op.crank_phases,
            "trim_residual": op.trim_residual, "periodic_coupling": op.periodic_coupling,
            "eccentricity": op.eccentricity}


def _op_from_dict(d: dict) -> LinearOperatingPoint:
    return LinearOperatingPoint(float(d["speed"]), dict(d["states"]), dict(d["inputs"]),
                                dict(d["outputs"]), int(d["crank_phases"]),
                                float(d["trim_residual"]), float(d["periodic_coupling"]),
                                dict(d.get("eccentricity", {})))




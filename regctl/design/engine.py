"""Design a strategy over its speed grid and write/read the gains file.

The gains file (JSON) is what a user loads into a drive or PLC: gains per
grid speed with their units, the robustness margins achieved, whether every
target is met (and by how much it is missed when not), and provenance.

Strategies are registered in :data:`REGISTRY`; each provides ``design``
(spec, plant, linear plants) -> per-speed entries and ``controller``
(gains document, plant) -> a :class:`regctl.controller.Controller`.
"""

from __future__ import annotations

import datetime as _dt
import json
import platform
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..errors import GainsFileError, RegctlError
from ..fileio import atomic_write_text, read_json_document
from ..plant import Plant
from ..progress import Progress
from .spec import DesignSpec

GAINS_FORMAT = "regctl-gains-1"


@dataclass(frozen=True)
class Strategy:
    """A registered strategy.

    ``loop(doc, index, lp, w) -> {colour: L_k}`` (optional) gives the
    loop-at-a-time transfers of schedule entry ``index`` on linear plant
    ``lp`` at frequencies ``w`` (negative-feedback convention), for plots.
    """

    design: Callable[[DesignSpec, Plant, Any], dict]
    controller: Callable[[dict, Plant], Any]
    loop: Callable | None = None


REGISTRY: dict[str, Strategy] = {}


def register(name: str, design: Callable, controller: Callable,
             loop: Callable | None = None) -> None:
    REGISTRY[name] = Strategy(design, controller, loop)


def _linear_plants(plant: Plant, speeds, bar: Progress):
    from ..linearize import Linearizer

    lin = Linearizer(plant)
    out = {}
    for i, v in enumerate(speeds):
        out[v] = lin.linearize(v, per_repeat=True)
        bar.update(i + 1)
    return out


def design(spec: DesignSpec, plant: Plant, *, progress: bool = False,
           command: str = "") -> dict:
    """Design ``spec`` on ``plant`` at every grid speed.

    Returns
    -------
    dict
        The gains document (see the module docstring); ``spec_met`` is False
        and ``unmet`` lists which target failed where and by how much when a
        spec cannot be met.
    """
    for v in spec.speeds:
        plant.check_speed(v, f"{spec.source}: design.speeds: grid speed")
    if spec.strategy not in REGISTRY:
        raise RegctlError(f"strategy {spec.strategy!r} has no designer")
    bar = Progress(len(spec.speeds) * 2, f"designing {spec.name}", enabled=progress)
    lps = _linear_plants(plant, spec.speeds, bar)
    body = REGISTRY[spec.strategy].design(spec, plant, lps)
    if spec.options.get("decouple"):
        from .decouple import design_decoupling

        if plant.n_units < 3:
            raise RegctlError(f"{spec.source}: {spec.strategy}.decouple = true, but plant "
                              f"{plant.name} has {plant.n_units} units: no loop has a "
                              "compensator upstream of it to decouple from")

        body["decoupling"] = design_decoupling(lps, plant,
                                               taps=int(spec.options["decouple_taps"]))
    bar.close()
    unmet = []
    for entry in body["schedule"]:
        for loop, checks in entry.get("checks", {}).items():
            for name, (met, got, target) in checks.items():
                if not met:
                    # the miss itself, not only both numbers: at 4 digits an
                    # Ms of 1.0000088 against 1 read "ms = 1, target 1"
                    unmet.append(f"speed {entry['speed']:g} m/s, loop {loop}: {name} = "
                                 f"{got:.7g}, target {target:.4g}, missed by "
                                 f"{abs(got - target):.3g}")
    doc = {
        "format": GAINS_FORMAT,
        "strategy": spec.strategy,
        "design": spec.name,
        "description": spec.description,
        "plant": plant.name,
        "n_units": plant.n_units,
        "speeds_m_per_s": list(spec.speeds),
        "sampling": "one sample per print repeat (register mark), Ts = circumference / speed",
        "robustness_targets": {"ms_max": spec.robustness.ms_max,
                               "pm_min_deg": spec.robustness.pm_min,
                               "gm_min": spec.robustness.gm_min,
                               "dm_min_s": spec.robustness.dm_min},
        "spec_met": not unmet,
        "unmet": unmet,
        **body,
        "provenance": provenance(plant, spec, command),
    }
    if spec.options.get("crank_ff"):
        # after the feedback's design: the adaptation's path is the loop's own
        doc["crank_ff"] = _crank_ff(spec, plant, lps, doc)
    return doc


def _crank_ff(spec: DesignSpec, plant: Plant, lps, doc: dict) -> dict:
    from .crankff import design_crank_ff
    from .loops import plant_channels, strategy_loops

    if not plant.effect("doctor_blade").enabled:
        raise RegctlError(f"{spec.source}: {spec.strategy}.crank_ff = true, but plant "
                          f"{plant.name} has no doctor blades (effects.doctor_blade is off): "
                          "there is no crank line to feed forward")
    o = spec.options
    speeds = list(lps)

    def loops(v: float, lp, w: np.ndarray):
        # loop-at-a-time L_k of the delivered feedback at w (None: not exposed)
        return strategy_loops(doc, speeds.index(v), lp, w, plant_channels(lp, w))

    return design_crank_ff(lps, plant, harmonics=int(o["crank_ff_harmonics"]),
                           step=float(o["crank_ff_step"]),
                           amplitude_max=float(o["crank_ff_max"]), loops=loops)


def provenance(plant: Plant, spec: DesignSpec | None = None, command: str = "") -> dict:
    """Where a gains file or report came from.

    The plant and design files are recorded as the user named them (a path as
    given on the command line, or ``<embedded NAME>`` for a file shipped with
    regctl), each with the SHA-256 of its bytes as loaded: never the absolute
    path of an installed package, which says nothing on another machine.

    Parameters
    ----------
    plant : Plant
        The press designed on.
    spec : DesignSpec, optional
        The design (adds ``design_source`` and, when loaded from a file,
        ``design_sha256``).
    command : str, optional
        The command line (default: ``sys.argv``).

    Returns
    -------
    dict
        Versions of regctl and its numerical libraries, the files, the
        command and the UTC date.
    """
    import casadi
    import control
    import osqp
    import scipy

    out = {
        "regctl": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__, "scipy": scipy.__version__, "control": control.__version__,
        "casadi": casadi.__version__, "osqp": getattr(osqp, "__version__", "?"),
        "plant_source": plant.source, "plant_sha256": plant.text_hash,
        "plant_fingerprint": plant.fingerprint(),
        "command": command or " ".join(sys.argv),
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }
    if spec is not None:
        out["design_source"] = spec.source
        if spec.sha256:
            out["design_sha256"] = spec.sha256
    return out


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, (np.floating, float)):
        f = float(o)
        return f if np.isfinite(f) else ("inf" if f > 0 else "-inf" if f < 0 else "nan")
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    return o


def write_gains(doc: dict, path: str | Path) -> Path:
    """Write a gains document atomically (JSON)."""
    return atomic_write_text(path, json.dumps(_jsonable(doc), indent=1) + "\n")


def _floats(o):
    if isinstance(o, dict):
        return {k: _floats(v) for k, v in o.items()}
    if isinstance(o, list):
        return [_floats(v) for v in o]
    if o == "inf":
        return float("inf")
    if o == "-inf":
        return float("-inf")
    if o == "nan":
        return float("nan")
    return o


def load_gains(path: str | Path) -> dict:
    """Read a gains file written by :func:`write_gains`."""
    doc = read_json_document(path, kind="gains file", fmt=GAINS_FORMAT,
                             writer="regctl design", error=GainsFileError)
    return _floats(doc)


def controller_from_gains(doc: dict, plant: Plant, source: str = "gains"):
    """The run-time controller of a gains document, checked against ``plant``."""
    if doc.get("n_units") != plant.n_units:
        raise GainsFileError(f"{source}: designed for {doc.get('n_units')} units, plant "
                             f"{plant.name} has {plant.n_units}")
    strat = doc.get("strategy")
    if strat not in REGISTRY:
        raise GainsFileError(f"{source}: unknown strategy {strat!r}")
    ctrl = REGISTRY[strat].controller(doc, plant)
    if doc.get("decoupling") is not None:
        from .decouple import Decoupled

        ctrl = Decoupled(ctrl, doc["decoupling"])
    # outside the decoupling: the feed-forward's weights already cancel what
    # each loop's feed-forward does to the later colours
    if doc.get("crank_ff") is not None:
        from .crankff import CrankFeedforward

        ctrl = CrankFeedforward(ctrl, doc["crank_ff"], plant)
    return ctrl


def load_controller(path: str | Path, plant: Plant, *, allow_other_plant: bool = False):
    """``regctl simulate --controller GAINS.json``: read, check in full
    (:func:`regctl.design.gainsfile.read_gains`) and build."""
    return load_checked_controller(path, plant, allow_other_plant=allow_other_plant)[0]


def load_checked_controller(path: str | Path, plant: Plant, *, allow_other_plant: bool = False):
    """``(controller, GainsFile)`` of a gains file checked for ``plant``."""
    from .gainsfile import read_gains

    gf = read_gains(path, plant, allow_other_plant=allow_other_plant)
    return build_controller(gf.doc, plant, str(path)), gf


def build_controller(doc: dict, plant: Plant, source: str):
    """:func:`controller_from_gains` of a checked document, with anything the
    strategy's constructor still refuses named with the file."""
    try:
        return controller_from_gains(doc, plant, source)
    except GainsFileError as err:
        text = str(err)
        if text.startswith("gains file:"):
            raise GainsFileError(f"{source}:{text[len('gains file:'):]}") from err
        raise
    except (KeyError, IndexError, TypeError) as err:
        raise GainsFileError(f"{source}: not a usable gains file ({type(err).__name__}: "
                             f"{err}); re-run `regctl design`") from err

"""Comparison of drive architectures (issue 26): ``regctl architectures``.

The paper (Seshadri, Pagilla, Lynch) closes with questions its press could
not answer: does an electronic line shaft (ELS) remove the register error
that strain variation causes, and how much would span tension control by the
cooling rollers add?  This module designs the same design files on presses
that differ only in their drive architecture (one web path, press8's),
validates each on the nonlinear press (:func:`regctl.closedloop.compare`)
and summarises, per press, design and scenario, with 95 % intervals over
seeds (:mod:`regctl.confidence`):

* register error per colour and over colours (mean RMS and peak of the true
  error ``etrue_k``), the worst colour;
* print-span tension variation (std of the span tensions ``T_j``, the
  load-cell sub-span with a cooling roller; ``Td_j`` behind it);
* actuator peak excursion (max |dl|), travel (sum |d dl|) and peak rate;
* the change against the baseline, the registered open loop of the same
  press (:data:`regctl.closedloop.BASELINE`), paired over seeds;

and states the answers in plain language computed from those numbers
(:func:`answers`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from .closedloop import BASELINE, STANDARD_SCENARIOS, compare, default_speeds
from .confidence import LEVEL, Estimate, format_estimate, t_interval
from .errors import RegctlError
from .fileio import atomic_write_many
from .plant import Plant

#: The default presses: press8's web path under each architecture of issue 26.
DEFAULT_PLANTS = ("press8", "press8_els", "press8_els_comp", "press8_cooled",
                  "press8_els_cooled", "press8_els_comp_cooled")

#: Scenarios whose disturbance is a strain (tension) variation, against
#: ``steady`` (the press's own disturbances only) for the strain question.
TENSION_SCENARIOS = ("tension-step", "tension-noise", "splice")

OPEN_LOOP = "open-loop"

#: Per-seed summary of a row group: how the per-run values combine into one
#: replicate (colours of one run share its disturbance, so a seed is the
#: replicate; :mod:`regctl.confidence`).  key -> (row column, reduction)
SUMMARY_KEYS = {
    "rms_error": ("rms_error", np.mean),
    "peak_error": ("peak_error", np.mean),
    "tension_std": ("tension_std", np.mean),
    "tension_std_behind": ("tension_std_behind", np.mean),
    "stroke_peak": ("stroke_peak", np.max),
    "travel": ("travel", np.mean),
    "max_rate": ("max_rate", np.max),
}

UNITS = {"rms_error": "m", "peak_error": "m", "tension_std": "N", "tension_std_behind": "N",
         "stroke_peak": "m", "travel": "m", "max_rate": "m/s", "speed": "m/s",
         "duration": "s"}


class ArchitectureError(RegctlError, ValueError):
    """The comparison cannot be made as asked (a design fails on a plant, ...)."""


@dataclass(frozen=True)
class Architecture:
    """What distinguishes one press of the comparison."""

    plant: str  #: the plant's name
    source: str  #: where it was read from
    drive: str  #: "mechanical" or "electronic"
    actuator: str  #: "compensator" or "phase"
    cooled: bool  #: driven cooling rollers with tension loops in the print spans

    @property
    def label(self) -> str:
        base = ("mechanical shaft + compensators" if self.drive == "mechanical" else
                "ELS, phase correction" if self.actuator == "phase" else "ELS + compensators")
        return base + (" + cooling-roller tension control" if self.cooled else "")

    @property
    def base_key(self) -> tuple[str, str]:
        return (self.drive, self.actuator)

    def to_dict(self) -> dict:
        return {"plant": self.plant, "source": self.source, "drive": self.drive,
                "actuator": self.actuator, "cooled": self.cooled, "label": self.label}


def architecture_of(plant: Plant) -> Architecture:
    """The architecture of ``plant`` (drive kind, register actuator, cooling)."""
    drive = plant.drive
    return Architecture(plant.name, plant.source, drive.kind, drive.actuator,
                        plant.cooling is not None)


def _interval(values: Sequence[float]) -> dict | None:
    vals = [float(v) for v in values if v is not None and math.isfinite(v)]
    return t_interval(vals).to_dict() if vals else None


def _per_seed(rows: list[dict], key: str, seeds: Sequence[int], unit: int | None = None
              ) -> list[float]:
    col, reduce = SUMMARY_KEYS[key]
    out = []
    for sd in seeds:
        vals = [float(r[col]) for r in rows if int(r["seed"]) == sd
                and (unit is None or int(r["unit"]) == unit)
                and r.get(col) is not None and math.isfinite(float(r[col]))]
        if vals:
            out.append(float(reduce(vals)))
    return out


def summarise(rows: list[dict]) -> list[dict]:
    """One entry per (plant, strategy, scenario): every figure of
    :data:`SUMMARY_KEYS` over colours and per colour, each the mean over
    seeds with its 95 % interval (``None`` where the press has no such
    quantity, e.g. no roller), the worst colour by mean RMS, and the change
    of the colour-mean RMS and peak against the open loop of the same press
    and scenario, paired over seeds (``1 - strategy / open loop``)."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["plant"], r["strategy"], r["scenario"]), []).append(r)
    out = []
    for (plant, strategy, scenario), rs in groups.items():
        seeds = sorted({int(r["seed"]) for r in rs})
        units = sorted({int(r["unit"]) for r in rs})
        entry = {"plant": plant, "architecture": rs[0]["architecture"], "strategy": strategy,
                 "scenario": scenario, "seeds": seeds,
                 "speeds": sorted({r["speed"] for r in rs if math.isfinite(r["speed"])}),
                 "duration": rs[0]["duration"]}
        for key in SUMMARY_KEYS:
            entry[key] = _interval(_per_seed(rs, key, seeds))
        colours = {}
        for k in units:
            colours[str(k)] = {key: _interval(_per_seed(rs, key, seeds, unit=k))
                               for key in SUMMARY_KEYS}
        entry["colours"] = colours
        worst = max(units, key=lambda k: colours[str(k)]["rms_error"]["mean"])
        entry["worst_colour"] = worst
        entry["worst_rms_error"] = colours[str(worst)]["rms_error"]
        entry["vs_open_loop"] = None
        if strategy != OPEN_LOOP:
            base = groups.get((plant, OPEN_LOOP, scenario))
            if base:
                entry["vs_open_loop"] = {key: _paired_ratio(rs, base, key, seeds)
                                         for key in ("rms_error", "peak_error")}
        out.append(entry)
    order = {p: i for i, p in enumerate(dict.fromkeys(r["plant"] for r in rows))}
    out.sort(key=lambda e: (order[e["plant"]], e["strategy"] != OPEN_LOOP, e["strategy"],
                            e["scenario"]))
    return out


def _paired_ratio(rows: list[dict], base: list[dict], key: str, seeds: Sequence[int]
                  ) -> dict | None:
    a = dict(zip(seeds, _per_seed(rows, key, seeds), strict=False))
    bseeds = sorted({int(r["seed"]) for r in base})
    b = dict(zip(bseeds, _per_seed(base, key, bseeds), strict=False))
    vals = [1.0 - a[s] / b[s] for s in seeds if s in a and s in b and b[s] > 0]
    return _interval(vals)


def _paired_difference(rows_a: list[dict], rows_b: list[dict], key: str) -> dict | None:
    """a - b of the per-seed figures, over the seeds both have (the
    simulator draws the same noise for the same seed: common random numbers)."""
    sa = sorted({int(r["seed"]) for r in rows_a})
    sb = sorted({int(r["seed"]) for r in rows_b})
    a = dict(zip(sa, _per_seed(rows_a, key, sa), strict=False))
    b = dict(zip(sb, _per_seed(rows_b, key, sb), strict=False))
    return _interval([a[s] - b[s] for s in sa if s in b])


def _paired_quadrature(rows_a: list[dict], rows_b: list[dict], key: str) -> dict | None:
    """sqrt(max(a^2 - b^2, 0)) of the per-seed figures over the seeds both
    have: the RMS of what a adds to b when the two are uncorrelated (the
    tension disturbance and the press's own doctor-blade cycle are)."""
    sa = sorted({int(r["seed"]) for r in rows_a})
    sb = sorted({int(r["seed"]) for r in rows_b})
    a = dict(zip(sa, _per_seed(rows_a, key, sa), strict=False))
    b = dict(zip(sb, _per_seed(rows_b, key, sb), strict=False))
    return _interval([math.sqrt(max(a[s] ** 2 - b[s] ** 2, 0.0)) for s in sa if s in b])


def _rows_of(rows: list[dict], plant: str, strategy: str, scenario: str) -> list[dict]:
    return [r for r in rows if r["plant"] == plant and r["strategy"] == strategy
            and r["scenario"] == scenario]


def _um(d: dict | None, digits: int = 2) -> str:
    return "n/a" if d is None else format_estimate(Estimate.from_dict(d), 1e6, "µm", digits)


def _n(d: dict | None, digits: int = 2) -> str:
    return "n/a" if d is None else format_estimate(Estimate.from_dict(d), 1.0, "N", digits)


def strain_answer(rows: list[dict], archs: Sequence[Architecture]) -> dict:
    """Does an ELS alone remove the register error strain variation causes?

    Measured on the open loop (nothing corrects the register) of every press
    without cooling rollers: the strain-caused part of a tension scenario is
    its colour-mean RMS minus that of ``steady`` (the press's own
    disturbances only) in quadrature, sqrt(RMS_s^2 - RMS_steady^2) per seed
    (the two are uncorrelated), with its interval over seeds.  ELS "alone removes it" when its
    strain-caused part is below 10 % of the mechanical shaft's, with the
    interval's upper end (the mean with one seed) as the figure.
    """
    scen = {r["scenario"] for r in rows}
    tension = [s for s in TENSION_SCENARIOS if s in scen]
    mech = [a for a in archs if a.drive == "mechanical" and not a.cooled]
    els = [a for a in archs if a.drive == "electronic" and not a.cooled]
    out: dict = {"scenarios": tension, "per_plant": {}, "sentences": []}
    if "steady" not in scen or not tension:
        out["sentences"].append("The strain question needs the steady scenario and a tension "
                                "scenario (tension-step, tension-noise or splice); not run.")
        return out
    for a in [*mech, *els]:
        steady = _rows_of(rows, a.plant, OPEN_LOOP, "steady")
        if not steady:
            continue
        per = {"steady": _interval(_per_seed(steady, "rms_error",
                                             sorted({int(r["seed"]) for r in steady})))}
        for s in tension:
            rs = _rows_of(rows, a.plant, OPEN_LOOP, s)
            if rs:
                per[s] = {"rms_error": _interval(_per_seed(
                    rs, "rms_error", sorted({int(r["seed"]) for r in rs}))),
                    "strain_part": _paired_quadrature(rs, steady, "rms_error")}
        out["per_plant"][a.plant] = per
    if not mech or not els:
        out["sentences"].append("The strain question needs a mechanical-shaft press and an ELS "
                                "press without cooling rollers; not both were compared.")
        return out
    m = mech[0]
    for e in els:
        pm, pe = out["per_plant"].get(m.plant), out["per_plant"].get(e.plant)
        if not pm or not pe:
            continue
        for s in tension:
            if s not in pm or s not in pe:
                continue
            xm, xe = pm[s]["strain_part"], pe[s]["strain_part"]
            if xm is None or xe is None:
                continue
            upper = xe["high"] if math.isfinite(xe["half_width"]) else xe["mean"]
            removed = xm["mean"] > 0 and upper < 0.1 * xm["mean"]
            share = (1.0 - xe["mean"] / xm["mean"]) if xm["mean"] > 0 else float("nan")
            verdict = "removes it" if removed else "does not remove it"
            ratio = (f" ({xe['mean'] / xm['mean']:.2f} times the mechanical shaft's)"
                     if xm["mean"] > 0 else "")
            out["sentences"].append(
                f"{s}: the register error strain variation causes (open-loop colour-mean RMS "
                f"beyond steady's, in quadrature, per seed) is {_um(xm)} on {m.plant} "
                f"({m.label}) and {_um(xe)} on {e.plant} ({e.label}); the ELS alone "
                f"{verdict}{ratio}. Its own disturbances (steady, open loop): "
                f"{_um(pm['steady'])} on {m.plant} against {_um(pe['steady'])} on {e.plant}.")
            out.setdefault("verdicts", []).append(
                {"scenario": s, "mechanical": m.plant, "els": e.plant, "removed": removed,
                 "share_removed": share})
    return out


def cooling_answer(rows: list[dict], archs: Sequence[Architecture]) -> dict:
    """How much the cooling rollers' tension control adds to each
    architecture: for each press with rollers and the press of the same drive
    without, per strategy and scenario, the change of the colour-mean RMS
    register error and of the load-cell span tension std (cooled minus not,
    paired over seeds)."""
    out: dict = {"pairs": [], "sentences": []}
    strategies = list(dict.fromkeys(r["strategy"] for r in rows))
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    for c in [a for a in archs if a.cooled]:
        bases = [a for a in archs if not a.cooled and a.base_key == c.base_key]
        if not bases:
            continue
        b = bases[0]
        for st in strategies:
            entry = {"base": b.plant, "cooled": c.plant, "strategy": st, "scenarios": {}}
            parts = []
            for s in scenarios:
                ra, rb = _rows_of(rows, c.plant, st, s), _rows_of(rows, b.plant, st, s)
                if not ra or not rb:
                    continue
                d_rms = _paired_difference(ra, rb, "rms_error")
                tb = _interval(_per_seed(rb, "tension_std", sorted({int(r["seed"])
                                                                    for r in rb})))
                tc = _interval(_per_seed(ra, "tension_std", sorted({int(r["seed"])
                                                                    for r in ra})))
                base_rms = _interval(_per_seed(rb, "rms_error", sorted({int(r["seed"])
                                                                        for r in rb})))
                entry["scenarios"][s] = {"rms_change": d_rms, "base_rms": base_rms,
                                         "tension_std_base": tb, "tension_std_cooled": tc}
                if d_rms is not None and base_rms is not None and base_rms["mean"] > 0:
                    rel = 100 * d_rms["mean"] / base_rms["mean"]
                    parts.append(f"{s} {_um(d_rms)} ({rel:+.0f} %; span tension std "
                                 f"{_n(tb)} -> {_n(tc)})")
            if entry["scenarios"]:
                out["pairs"].append(entry)
                worse = [s for s, v in entry["scenarios"].items() if v["rms_change"]
                         and Estimate.from_dict(v["rms_change"]).low > 0]
                better = [s for s, v in entry["scenarios"].items() if v["rms_change"]
                          and Estimate.from_dict(v["rms_change"]).high < 0]
                verdict = (f"better on {', '.join(better)}" if better else "better nowhere")
                verdict += f", worse on {', '.join(worse)}" if worse else ", worse nowhere"
                out["sentences"].append(
                    f"Cooling-roller tension control on {b.label} ({b.plant} -> {c.plant}), "
                    f"{st}: colour-mean RMS register error changes by " + "; ".join(parts)
                    + f". Separated by the paired interval: {verdict}.")
    if not out["pairs"]:
        out["sentences"].append("No press with cooling rollers was compared with the same "
                                "drive without them; the tension-control question is not "
                                "answered.")
    return out


def best_answer(summary: list[dict]) -> list[str]:
    """Per scenario, the press and design with the lowest colour-mean RMS."""
    out = []
    for s in dict.fromkeys(e["scenario"] for e in summary):
        es = [e for e in summary if e["scenario"] == s and e["rms_error"] is not None]
        if not es:
            continue
        best = min(es, key=lambda e: e["rms_error"]["mean"])
        out.append(f"{s}: lowest colour-mean RMS register error {_um(best['rms_error'])} with "
                   f"{best['strategy']} on {best['plant']} ({best['architecture']}); worst "
                   f"colour {best['worst_colour']} {_um(best['worst_rms_error'])}.")
    return out


INTERACTION_NOTE = ("Which units interact, and at which frequencies: `regctl interaction "
                    "PLANT` (RGA of compensators to registers over frequency, how far a "
                    "step at one unit travels downstream; docs/interaction.md). This "
                    "comparison does not repeat it.")


def answers(rows: list[dict], summary: list[dict], archs: Sequence[Architecture]) -> dict:
    """The plain-language answers to issue 26's questions, from the numbers."""
    strain = strain_answer(rows, archs)
    cooling = cooling_answer(rows, archs)
    return {"strain": strain, "cooling": cooling, "best": best_answer(summary),
            "interaction": INTERACTION_NOTE,
            "sentences": [*strain["sentences"], *cooling["sentences"], *best_answer(summary),
                          INTERACTION_NOTE]}


def run_architectures(plants: Sequence[Plant], specs: Sequence, *,
                      scenarios: Sequence[str] = STANDARD_SCENARIOS,
                      speeds: Sequence[float] | None = None, seeds: Sequence[int] = (0, 1, 2),
                      duration: float | None = None, progress: bool = False,
                      log: Callable[[str], None] | None = None) -> dict:
    """Design every spec on every plant and validate all in closed loop.

    Parameters
    ----------
    plants : sequence of Plant
        The presses (distinct names).
    specs : sequence of DesignSpec
        The designs; each is designed on each plant
        (:func:`regctl.design.engine.design`).  The open loop is always run.
    scenarios, speeds, seeds, duration
        As :func:`regctl.closedloop.compare` (``speeds`` None: each plant's
        low, nominal and maximum speed).
    log : callable, optional
        Called with one line per step.

    Returns
    -------
    dict
        ``architectures`` (per plant), ``designs`` (per plant and design: met,
        the misses), ``rows`` (every run's rows with ``plant``,
        ``architecture`` and ``duration``), ``errors`` (runs that failed, with
        their error), ``summary`` (:func:`summarise`), ``answers``
        (:func:`answers`), ``baseline``, ``seeds``, ``seconds``.

    Raises
    ------
    ArchitectureError
        A design cannot be made on a plant (the message names both).
    """
    from .design import strategies  # noqa: F401 - registers the strategies
    from .design.engine import design
    from .scenarios import get_scenario

    say = log or (lambda s: None)
    t0 = time.perf_counter()
    names = [p.name for p in plants]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise ArchitectureError(f"--plants: plant {dup!r} is named twice; expected distinct "
                                "presses")
    archs = [architecture_of(p) for p in plants]
    docs: dict[str, dict[str, dict]] = {}
    designs: dict[str, dict] = {}
    for p in plants:
        docs[p.name] = {}
        designs[p.name] = {}
        for spec in specs:
            say(f"designing {spec.name} ({spec.source}) on {p.name}")
            try:
                doc = design(spec, p, progress=progress)
            except (RegctlError, ValueError, ArithmeticError, np.linalg.LinAlgError) as err:
                msg = str(err).splitlines()[0] if str(err) else type(err).__name__
                raise ArchitectureError(f"design {spec.source} ({spec.name}) on plant "
                                        f"{p.name} ({p.source}) failed: {msg}") from err
            docs[p.name][spec.name] = doc
            designs[p.name][spec.name] = {"source": spec.source, "spec_met": doc["spec_met"],
                                          "unmet": list(doc.get("unmet", []))}
    rows: list[dict] = []
    errors: list[dict] = []
    for p, a in zip(plants, archs, strict=True):
        for strategy in [OPEN_LOOP, *docs[p.name]]:
            say(f"closed-loop runs: {strategy} on {p.name} ({a.label})")
            sub = {} if strategy == OPEN_LOOP else {strategy: docs[p.name][strategy]}
            try:
                got = compare(p, sub, scenarios=tuple(scenarios), speeds=speeds,
                              seed=tuple(seeds), duration=duration, progress=progress,
                              open_loop=strategy == OPEN_LOOP, harris=False)
            except (RegctlError, ArithmeticError, FloatingPointError) as err:
                errors.append({"plant": p.name, "strategy": strategy,
                               "error": f"{type(err).__name__}: {err}"})
                say(f"  failed: {type(err).__name__}: {err}")
                continue
            for r in got:
                sc = get_scenario(r["scenario"])
                r["plant"] = p.name
                r["architecture"] = a.label
                r["duration"] = float(duration if duration is not None else sc.duration)
            rows += got
    summary = summarise(rows) if rows else []
    return {"architectures": [a.to_dict() for a in archs], "designs": designs, "rows": rows,
            "errors": errors, "summary": summary, "answers": answers(rows, summary, archs),
            "baseline": f"the open loop of the same press: {BASELINE}", "level": LEVEL,
            "seeds": list(seeds), "scenarios": list(scenarios),
            "speeds": {p.name: list(speeds if speeds is not None else default_speeds(p))
                       for p in plants},
            "seconds": time.perf_counter() - t0}


#: architectures.csv: one row per (plant, strategy, scenario, colour); colour
#: "all" is the mean over colours (stroke_peak and max_rate: the largest).
CSV_COLUMNS = ("plant", "architecture", "strategy", "scenario", "colour", "n_seeds", "seeds",
               "duration", *(f"{k}{s}" for k in SUMMARY_KEYS for s in ("", "_ci")),
               "rms_change_vs_open_loop", "rms_change_vs_open_loop_ci", "design_met")


def csv_rows(result: dict) -> list[dict]:
    """The rows of architectures.csv (SI units; ``_ci``: the 95 % half-width)."""
    out = []
    for e in result["summary"]:
        met = ("" if e["strategy"] == OPEN_LOOP
               else result["designs"][e["plant"]][e["strategy"]]["spec_met"])
        vs = (e.get("vs_open_loop") or {}).get("rms_error")
        for colour, figs in [("all", e), *e["colours"].items()]:
            row = {"plant": e["plant"], "architecture": e["architecture"],
                   "strategy": e["strategy"], "scenario": e["scenario"], "colour": colour,
                   "n_seeds": len(e["seeds"]), "seeds": " ".join(map(str, e["seeds"])),
                   "duration": e["duration"], "design_met": met,
                   "rms_change_vs_open_loop": vs["mean"] if vs and colour == "all" else None,
                   "rms_change_vs_open_loop_ci":
                       vs["half_width"] if vs and colour == "all" else None}
            for k in SUMMARY_KEYS:
                d = figs[k]
                row[k] = None if d is None else d["mean"]
                row[f"{k}_ci"] = None if d is None else d["half_width"]
            out.append(row)
    return out


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.6g}"
    return str(v)


def figure_png(result: dict) -> bytes:
    """Colour-mean RMS register error with 95 % intervals, per scenario
    (panels), press (groups) and strategy (bars), as PNG bytes."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    summary = result["summary"]
    scen = list(dict.fromkeys(e["scenario"] for e in summary)) or ["(none)"]
    plants = [a["plant"] for a in result["architectures"]]
    strategies = list(dict.fromkeys(e["strategy"] for e in summary))
    ncol = min(3, len(scen))
    nrow = math.ceil(len(scen) / ncol)
    fig = Figure(figsize=(5.0 * ncol, 3.6 * nrow), layout="constrained")
    axes = fig.subplots(nrow, ncol, squeeze=False)
    width = 0.8 / max(1, len(strategies))
    for i, s in enumerate(scen):
        ax = axes[i // ncol][i % ncol]
        for j, st in enumerate(strategies):
            xs, ys, es = [], [], []
            for x, p in enumerate(plants):
                e = next((e for e in summary if e["plant"] == p and e["strategy"] == st
                          and e["scenario"] == s), None)
                if e is None or e["rms_error"] is None:
                    continue
                hw = e["rms_error"]["half_width"]
                xs.append(x + (j - (len(strategies) - 1) / 2) * width)
                ys.append(1e6 * e["rms_error"]["mean"])
                es.append(1e6 * hw if math.isfinite(hw) else 0.0)
            ax.bar(xs, ys, width, yerr=es, capsize=2, label=st)
        ax.set_title(s)
        ax.set_xticks(range(len(plants)))
        ax.set_xticklabels([p.replace("press8", "p8") for p in plants], rotation=30,
                           ha="right", fontsize=8)
        ax.set_ylabel("colour-mean RMS register error [µm]")
        ax.grid(axis="y", alpha=0.3)
    for i in range(len(scen), nrow * ncol):
        axes[i // ncol][i % ncol].set_visible(False)
    axes[0][0].legend(fontsize=8)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    return buf.getvalue()


def _cell_um(d: dict | None) -> str:
    if d is None:
        return "–"
    hw = d["half_width"]
    return f"{1e6 * d['mean']:.2f}" + (f" ± {1e6 * hw:.2f}" if math.isfinite(hw) else "")


def _cell(d: dict | None, scale: float = 1.0, digits: int = 2, signed: bool = False) -> str:
    if d is None:
        return "–"
    hw = d["half_width"]
    return (f"{scale * d['mean']:+.{digits}f}" if signed else f"{scale * d['mean']:.{digits}f}"
            ) + (f" ± {abs(scale) * hw:.{digits}f}" if math.isfinite(hw) else "")


def markdown_table(result: dict) -> str:
    """The summary as a Markdown table (register in µm, tension in N,
    stroke and travel in mm, rate in mm/s: display units, named)."""
    head = ("| press | design | scenario | s | mean RMS [µm] | worst colour RMS [µm] | "
            "mean peak [µm] | span T std [N] | behind roller Td std [N] | peak stroke [mm] | "
            "travel [mm] | peak rate [mm/s] | RMS change vs open loop |")
    lines = [head, "| " + " | ".join(["---"] * 13) + " |"]
    for e in result["summary"]:
        vs = (e.get("vs_open_loop") or {}).get("rms_error")
        met = "" if e["strategy"] == OPEN_LOOP else (
            "" if result["designs"][e["plant"]][e["strategy"]]["spec_met"] else " (misses)")
        lines.append(
            f"| {e['plant']} | {e['strategy']}{met} | {e['scenario']} | {e['duration']:g} | "
            f"{_cell_um(e['rms_error'])} | c{e['worst_colour']} "
            f"{_cell_um(e['worst_rms_error'])} | {_cell_um(e['peak_error'])} | "
            f"{_cell(e['tension_std'])} | {_cell(e['tension_std_behind'])} | "
            f"{_cell(e['stroke_peak'], 1e3, 3)} | {_cell(e['travel'], 1e3, 2)} | "
            f"{_cell(e['max_rate'], 1e3, 2)} | "
            + ("–" if vs is None else f"{_cell(vs, -100, 0, signed=True)} %") + " |")
    return "\n".join(lines)


def html_page(result: dict) -> str:
    """index.html: the answers, the table and the figure."""
    from html import escape

    def li(items) -> str:
        return "".join(f"<li>{escape(s)}</li>" for s in items)

    misses = [f"{d} on {p}: " + "; ".join(v["unmet"]) for p, ds in result["designs"].items()
              for d, v in ds.items() if not v["spec_met"]]
    errs = [f"{e['strategy']} on {e['plant']}: {e['error']}" for e in result["errors"]]
    rows = []
    for e in result["summary"]:
        vs = (e.get("vs_open_loop") or {}).get("rms_error")
        rows.append("<tr>" + "".join(f"<td>{escape(str(c))}</td>" for c in (
            e["plant"], e["architecture"], e["strategy"], e["scenario"],
            _cell_um(e["rms_error"]), f"c{e['worst_colour']} {_cell_um(e['worst_rms_error'])}",
            _cell_um(e["peak_error"]), _cell(e["tension_std"]), _cell(e["tension_std_behind"]),
            _cell(e["stroke_peak"], 1e3, 3), _cell(e["travel"], 1e3, 2),
            _cell(e["max_rate"], 1e3, 2),
            "–" if vs is None else f"{_cell(vs, -100, 0, signed=True)} %"))
            + "</tr>")
    seeds = ", ".join(map(str, result["seeds"]))
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>regctl architectures</title>
<style>body{{font-family:sans-serif;max-width:80em;margin:1em auto}}
table{{border-collapse:collapse;font-size:85%}}td,th{{border:1px solid #ccc;padding:2px 5px}}
</style></head><body>
<h1>Drive architectures compared</h1>
<p>Every figure is the mean over seeds {escape(seeds)} with its {100 * result['level']:.0f} %
Student-t interval (each seed's mean over colours and speeds is one replicate). Baseline:
{escape(result['baseline'])}. {len(result['rows'])} rows, {result['seconds']:.0f} s.</p>
<h2>Answers</h2><ul>{li(result['answers']['sentences'])}</ul>
<h2>Design targets missed</h2><ul>{li(misses) or '<li>none</li>'}</ul>
<h2>Runs that failed</h2><ul>{li(errs) or '<li>none</li>'}</ul>
<h2>Register error, span tension and actuator use</h2>
<p><img src="architectures.png" alt="colour-mean RMS register error per press, design and
scenario"></p>
<table><tr><th>press</th><th>architecture</th><th>design</th><th>scenario</th>
<th>mean RMS [µm]</th><th>worst colour RMS [µm]</th><th>mean peak [µm]</th>
<th>span T std [N]</th><th>behind roller Td std [N]</th><th>peak stroke [mm]</th>
<th>travel [mm]</th><th>peak rate [mm/s]</th><th>RMS change vs open loop</th></tr>
{''.join(rows)}</table>
<p>Per colour: architectures.csv and architectures.json. Stroke: max |dl| (the
compensator's span change or, with phase correction, r·dphi); travel: sum |d dl|.</p>
</body></html>
"""


def write_outputs(result: dict, folder) -> None:
    """DIR/architectures.json, .csv, .png and index.html, written together
    (:func:`regctl.fileio.atomic_write_many`; the JSON records the others'
    SHA-256)."""
    import csv
    from pathlib import Path

    from . import __version__
    from .report.summary import jsonable

    folder = Path(folder)
    crow = csv_rows(result)
    png = figure_png(result)
    page = html_page(result)

    def w_csv(f) -> None:
        wr = csv.DictWriter(f, fieldnames=list(CSV_COLUMNS))
        wr.writeheader()
        for r in crow:
            wr.writerow({c: _fmt(r.get(c)) for c in CSV_COLUMNS})

    def w_png(f) -> None:
        f.flush()
        f.buffer.write(png)
        f.buffer.flush()

    doc = jsonable({**{k: v for k, v in result.items() if k != "rows"},
                    "regctl_version": __version__, "units": UNITS,
                    "csv_columns": list(CSV_COLUMNS),
                    "rows": result["rows"]})
    atomic_write_many(
        {folder / "architectures.csv": w_csv, folder / "architectures.png": w_png,
         folder / "index.html": lambda f: f.write(page)},
        manifest=folder / "architectures.json", meta=doc, indent=None)

"""Every number of the report in one dict (SI units), and the ranking.

:func:`assemble` turns what the pipeline computed into the summary that is
written as ``summary.json`` and rendered as the page: the page shows nothing
that is not in here.  Units are SI throughout (m, s, m/s, N, rad/s); degrees
for phase margins as in the gains files.

The ranking metric (:data:`METRIC`) and the eligibility rule of the
recommendation are stated in the summary itself.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..closedloop import HARRIS_SUFFIX, harris_table, minimum_variance_bound, targets
from ..confidence import Estimate, t_interval
from ..design.engine import provenance
from ..design.loops import exposes_loop
from ..design.spec import DesignSpec
from ..harris import harris_target
from ..plant import EFFECT_IDS, Plant
from ..scenarios import get_scenario
from .output import REPORT_FORMAT, safe_name

METRIC = {
    "name": "mean RMS registration error",
    "key": "score",
    "unit": "m",
    "description": "mean over every closed-loop run (scenario and speed) and every colour of "
                   "the RMS of the true registration error from the disturbance onset; "
                   "lower is better",
    "eligibility": "every robustness target met at every design speed, no compensator "
                   "limit violation, no diverged run",
}

#: Margin columns of the tables, in order: key, label, display unit.
MARGIN_COLUMNS = (
    ("gain_margin", "gain margin", ""), ("phase_margin", "phase margin", "deg"),
    ("delay_margin", "delay margin", "s"), ("disk_margin", "disk margin α", ""),
    ("disk_gain_margin", "disk gain margin", ""), ("disk_phase_margin", "disk phase margin",
                                                   "deg"),
    ("ms", "Ms", ""), ("mt", "Mt", ""),
)

_SECTIONS = (("line", "Line"), ("web", "Web"), ("motor", "Print-section motor"),
             ("pull_rolls", "Pull rolls"), ("sensor", "Sensors"),
             ("simulation", "Simulation"))


# ----------------------------------------------------------------------- JSON
def jsonable(o: Any) -> Any:
    """Plain JSON types; non-finite floats become the strings ``"inf"``,
    ``"-inf"`` and ``"nan"`` (what the gains files do)."""
    if isinstance(o, dict):
        return {str(k): jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return jsonable(o.tolist())
    if isinstance(o, (bool, np.bool_)):
        return bool(o)
    if isinstance(o, (int, np.integer)):
        return int(o)
    if isinstance(o, (float, np.floating)):
        f = float(o)
        return f if math.isfinite(f) else ("nan" if math.isnan(f) else
                                           ("inf" if f > 0 else "-inf"))
    return o


def number(v: Any) -> float:
    """A summary value back as a float (``"inf"`` -> inf, None -> nan)."""
    if v is None:
        return math.nan
    if isinstance(v, str):
        return float(v)
    return float(v)


def write_json(summary: dict, path: Path) -> None:
    """Write ``summary.json`` (into the staging folder, which is renamed as a
    whole: the file needs no atomic write of its own)."""
    path.write_text(json.dumps(jsonable(summary), indent=1, ensure_ascii=False) + "\n",
                    encoding="utf-8")


# ---------------------------------------------------------------------- press
def _params(obj: Any) -> list[dict]:
    out = []
    for f in dataclasses.fields(obj):
        rule = f.metadata.get("rule")
        value = getattr(obj, f.name)
        if isinstance(value, bool) or not isinstance(value, (int, float, str)):
            continue
        out.append({"key": f.name, "value": value, "unit": getattr(rule, "unit", "-")})
    return out


def press_summary(plant: Plant, lps: dict, run_speeds: Sequence[float]) -> dict:
    """The press: parameters with units, operating speeds, delays, effects."""
    sections = [{"name": n, "title": t, "parameters": _params(getattr(plant, n))}
                for n, t in _SECTIONS]
    if plant.electronic:  # issue 26: the drive the register loops act through
        drive = _params(plant.drive) + (_params(plant.servo) if plant.servo else [])
        sections.insert(3, {"name": "drive", "title": "Drive (electronic line shaft)",
                            "parameters": drive})
        sections[2]["title"] = "Virtual master (speed loop only)"
    if plant.cooling is not None:
        spans = ", ".join(str(j) for j in plant.cooling.spans)
        sections.insert(len(sections) - 2, {
            "name": "cooling", "title": f"Cooling rollers (print spans {spans})",
            "parameters": [{"key": "spans", "value": spans, "unit": "-"},
                           *_params(plant.cooling.params)]})
    unit_rows = []
    for f in dataclasses.fields(plant.units[0]):
        rule = f.metadata.get("rule")
        unit_rows.append({"key": f.name, "unit": getattr(rule, "unit", "-"),
                          "values": [getattr(u, f.name) for u in plant.units]})
    unit_rows += [
        {"key": "circumference", "unit": "m", "values": [u.circumference for u in plant.units]},
        {"key": "span_length", "unit": "m", "values": [u.span_length for u in plant.units]},
    ]
    delays = []
    for v in sorted(lps):
        lp = lps[v]
        blade = lp.blade
        delays.append({
            "speed": v, "sample_time": lp.dt, "states": lp.n_states,
            "blade_frequency": float(min(blade.frequency)) if blade is not None
            and len(blade.frequency) else None,
            "colours": [{"unit": d.unit, "tau1": d.tau1, "tau2": d.tau2,
                         "tau1_samples": d.tau1_samples, "tau2_samples": d.tau2_samples}
                        for d in lp.delays]})
    effects = []
    for eid in EFFECT_IDS:
        if eid not in plant.effects:
            continue
        e = plant.effect(eid)
        effects.append({"id": eid, "enabled": e.enabled, "units": list(e.units),
                        "parameters": _params(e.params) if e.params is not None else []})
    return {"name": plant.name, "description": plant.description, "source": plant.source,
            "register_actuator": plant.drive.actuator,
            "sha256": plant.text_hash, "fingerprint": plant.fingerprint(),
            "n_units": plant.n_units, "sections": sections, "units": unit_rows,
            "speeds": {"min": plant.line.min_speed, "nominal": plant.line.nominal_speed,
                       "max": plant.line.max_speed, "linearised": sorted(lps),
                       "runs": list(run_speeds)},
            "delays": delays, "effects": effects}


# ----------------------------------------------------------------- strategies
def _flat(d: dict, prefix: str = "") -> tuple[dict, dict]:
    """Numeric leaves of ``d`` (nested keys joined by '.') and the shapes of
    its matrices (lists)."""
    nums, mats = {}, {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, (bool, np.bool_)):
            continue  # switches are not gains
        if isinstance(v, (int, float, np.integer, np.floating)):
            nums[key] = v.item() if isinstance(v, np.generic) else v
        elif isinstance(v, str) and v in ("inf", "-inf", "nan"):
            nums[key] = float(v)
        elif isinstance(v, dict):
            n, m = _flat(v, key + ".")
            nums.update(n)
            mats.update(m)
        elif isinstance(v, (list, tuple, np.ndarray)):
            mats[key] = [int(n) for n in np.shape(np.asarray(v, dtype=object))]
    return nums, mats


def gains_tables(doc: dict) -> tuple[list[dict], list[dict]]:
    """Tables of the gains per speed (and colour, for per-unit designs), one
    per group of nested values, and the matrices the page only names.

    Generic over strategies: per-unit designs keep their gains in
    ``schedule[i]["loops"][k]``, coupled ones at the entry level.
    """
    groups: dict[str, dict] = {}
    matrices: dict[str, list] = {}
    skip = {"margins", "checks", "speed", "loops", "internal_model"}
    for entry in doc["schedule"]:
        if isinstance(entry.get("loops"), dict):
            items = [(int(k), g) for k, g in entry["loops"].items()]
        else:
            items = [(None, entry)]
        for unit, g in items:
            nums, mats = _flat({k: v for k, v in g.items() if k not in skip})
            for name, shape in mats.items():
                matrices.setdefault(name, shape)
            if "internal_model" in g:
                for name, m in g["internal_model"].items():
                    matrices.setdefault(f"internal_model.{name}",
                                        list(np.shape(np.asarray(m, dtype=float))))
            by_group: dict[str, dict] = {}
            for key, v in nums.items():
                grp, _, rest = key.rpartition(".")
                by_group.setdefault(grp, {})[rest if grp else key] = v
            for grp, vals in by_group.items():
                t = groups.setdefault(grp, {"group": grp, "columns": [], "rows": []})
                for c in vals:
                    if c not in t["columns"]:
                        t["columns"].append(c)
                t["rows"].append({"speed": entry["speed"], "unit": unit, "values": vals})
    tables = [groups[g] for g in sorted(groups, key=lambda g: (g != "", g))]
    return tables, [{"name": n, "shape": s} for n, s in matrices.items()]


def loop_margins_of(entry: dict) -> dict[str, dict]:
    """Loop-at-a-time margins of one schedule entry, colour -> margins dict
    (per-unit designs: ``loops[k]["margins"]``; coupled designs:
    ``margins["loop_at_a_time"]``)."""
    loops = entry.get("loops")
    if isinstance(loops, dict) and all(isinstance(g, dict) and "margins" in g
                                       for g in loops.values()):
        return {str(k): g["margins"] for k, g in loops.items()}
    m = entry.get("margins")
    if isinstance(m, dict) and isinstance(m.get("loop_at_a_time"), dict):
        return {str(k): v for k, v in m["loop_at_a_time"].items()}
    return {}


def _checks(raw: dict) -> dict:
    return {n: {"met": bool(c[0]), "achieved": number(c[1]), "target": number(c[2])}
            for n, c in raw.items()}


def margins_summary(doc: dict) -> tuple[list[dict], list[dict]]:
    """Margin rows (speed, colour, margins, checks, pass) and per-speed
    whole-loop figures (multi-loop disk margin, closed-loop checks)."""
    rows, whole = [], []
    for entry in doc["schedule"]:
        per = loop_margins_of(entry)
        checks = entry.get("checks", {})
        for k, m in sorted(per.items(), key=lambda kv: int(kv[0])):
            c = _checks(checks.get(k, {}))
            rows.append({"speed": entry["speed"], "unit": int(k),
                         **{key: number(m.get(key)) for key, _, _ in MARGIN_COLUMNS},
                         "checks": c, "pass": all(x["met"] for x in c.values())})
        other = {k: _checks(v) for k, v in checks.items() if k not in per}
        scalars = {}
        m = entry.get("margins")
        if isinstance(m, dict):
            scalars = {k: number(v) for k, v in m.items()
                       if not isinstance(v, (dict, list)) and k != "loop_at_a_time"}
        if other or scalars:
            whole.append({"speed": entry["speed"], "values": scalars, "checks": other,
                          "pass": all(x["met"] for c in other.values() for x in c.values())})
    return rows, whole


def _runs_of(results: list[dict]) -> list[dict]:
    """The runs as the page shows them: per colour the metric rows merged with
    the compensator activity."""
    out = []
    for r in results:
        act = {a["unit"]: a for a in r["activity"]}
        colours = []
        for row in r["rows"]:
            k = row["unit"]
            colours.append({key: row[key] for key in (
                "unit", "peak_error", "rms_error", "settling_time", "travel", "max_rate",
                "violations", "variance", "linear_peak_error", "linear_rms_error")} | {
                key: act[k][key] for key in ("stroke_use", "rate_use", "time_at_stroke",
                                            "time_at_rate_limit")})
        fallbacks = r["rows"][0]["fallbacks"] if r["rows"] else r["controller"].get(
            "fallbacks", 0)
        out.append({"scenario": r["scenario"], "speed": r["speed"], "duration": r["duration"],
                    "harris": bool(r.get("harris")), "status": r["status"],
                    "colours": colours, "fallbacks": fallbacks,
                    "controller": r["controller"], "wall_time_s": r["wall_time_s"]})
    return out


def _score(runs: list[dict]) -> float:
    vals = [c["rms_error"] for r in runs if not r["harris"] for c in r["colours"]]
    return float(np.mean(vals)) if vals else math.nan


def order_runs(results: list[dict], scenarios) -> list[dict]:
    """Runs in the page's order: scenarios as given, speeds rising, the
    Harris-index run last."""
    order = {sc.name: i for i, sc in enumerate(scenarios)}
    return sorted(results, key=lambda r: (bool(r.get("harris")), order[r["base_scenario"]],
                                          r["speed"] if math.isfinite(r["speed"]) else 0.0))


def _run_label(r: dict) -> str:
    return r["scenario"] + ("" if not math.isfinite(r["speed"])
                            else f" {60 * r['speed']:.0f} m/min")


def comparison_table(runs: dict[str, list[dict]], names: Sequence[str], scenarios) -> dict:
    """Mean RMS and largest peak error over colours, per strategy and run
    (the comparison figure's data)."""
    labels, rms, peak = None, [], []
    for n in names:
        rs = [r for r in order_runs(runs.get(n, []), scenarios) if not r.get("harris")]
        if labels is None:
            labels = [_run_label(r) for r in rs]
        rms.append([float(np.mean([x["rms_error"] for x in r["rows"]])) if r["rows"]
                    else math.nan for r in rs])
        peak.append([float(np.max([x["peak_error"] for x in r["rows"]])) if r["rows"]
                     else math.nan for r in rs])
    return {"runs": labels or [], "strategies": list(names), "rms": rms, "peak": peak}


def strategy_summary(spec: DesignSpec, doc: dict, linear: dict, results: list[dict],
                     figures: dict, scenarios: Sequence, design_time: float) -> dict:
    """Everything the page shows about one design.

    Parameters
    ----------
    spec : DesignSpec
    doc : dict
        Its gains document.
    linear : dict
        The result of :func:`regctl.report.tasks.linear_task`.
    results : list of dict
        Its runs (:func:`regctl.report.tasks.run_task`).
    figures : dict
        Figure files by kind.
    scenarios : sequence of ScenarioRun
        The order of the runs.
    design_time : float
        Wall time of the design [s].
    """
    tables, matrices = gains_tables(doc)
    margins, whole = margins_summary(doc)
    runs = _runs_of(order_runs(results, scenarios))
    violations = int(sum(c["violations"] for r in runs for c in r["colours"]))
    diverged = [r for r in runs if r["status"] != "ok"]
    reasons = []
    if not doc["spec_met"]:
        reasons.append(f"{len(doc['unmet'])} robustness target(s) not met")
    if violations:
        reasons.append(f"{violations} compensator limit violation(s)")
    if diverged:
        reasons.append(f"{len(diverged)} run(s) diverged")
    # the loops the plots show must reproduce the design's own margins
    worst = 0.0
    per_speed = []
    for s, entry in zip(linear["speeds"], doc["schedule"], strict=True):
        design_m = loop_margins_of(entry)
        if s["recomputed"]:
            for k, m in s["recomputed"].items():
                ref = design_m.get(k, {})
                for key, _, _ in MARGIN_COLUMNS:
                    a, b = number(m.get(key)), number(ref.get(key))
                    if math.isfinite(a) and math.isfinite(b):
                        worst = max(worst, abs(a - b) / max(abs(b), 1e-12))
        per_speed.append({"speed": s["speed"], "loop_figure": s["loop_figure"],
                          "linear": s["linear"]})
    exposed = exposes_loop(doc["strategy"])
    from ..design.strategies import coupling_warning

    notes = {k: v for k, v in doc.items() if k.endswith("_note") or k == "fallback"
             if isinstance(v, str)}
    warn = coupling_warning(doc)
    if warn:
        notes["coupling_warning"] = warn
    return {
        "name": spec.name, "strategy": doc["strategy"], "description": doc.get("description", ""),
        "source": spec.source, "spec_met": bool(doc["spec_met"]), "unmet": list(doc["unmet"]),
        "targets": doc.get("robustness_targets", {}), "gains_file": None,
        "gain_units": {str(k): str(v) for k, v in doc.get("gain_units", {}).items()},
        "notes": notes,
        "gains": tables, "matrices": matrices, "margins": margins, "whole_loop": whole,
        "loop_exposed": exposed,
        "loop_check": worst if exposed else None,
        "speeds": per_speed, "linear_figure": linear["linear_figure"],
        "runs": runs, "runs_figure": figures.get("runs"),
        "score": _score(runs), "violations": violations,
        "fallbacks": int(sum(r["fallbacks"] for r in runs)),
        "eligible": not reasons, "reasons": reasons, "design_time_s": design_time,
    }


# ------------------------------------------------------------------ comparison
def _relative(a: float, b: float) -> float:
    """(a - b) / b: the relative change from b to a."""
    return (a - b) / b if b else math.nan


def recommend(strategies: list[dict], open_loop_score: float) -> tuple[list[dict], dict]:
    """Ranking by :data:`METRIC` (eligible strategies first) and the
    recommendation computed from it."""
    ranked = sorted(strategies, key=lambda s: (not s["eligible"], _nan_last(s["score"])))
    ranking = [{"rank": i + 1, "name": s["name"], "score": s["score"],
                "eligible": s["eligible"], "reasons": s["reasons"],
                "vs_open_loop": _relative(s["score"], open_loop_score)}
               for i, s in enumerate(ranked)]
    ok = [r for r in ranking if r["eligible"]]
    rec: dict = {"name": None, "score": None, "runner_up": None, "runner_up_score": None,
                 "margin": None, "margin_relative": None, "vs_open_loop": None,
                 "open_loop_score": open_loop_score}
    if ok:
        best = ok[0]
        rec.update(name=best["name"], score=best["score"],
                   vs_open_loop=best["vs_open_loop"])
        if len(ok) > 1:
            r2 = ok[1]
            rec.update(runner_up=r2["name"], runner_up_score=r2["score"],
                       margin=r2["score"] - best["score"],
                       margin_relative=_relative(r2["score"], best["score"]))
            by_name = {s["name"]: s for s in strategies}
            diff = paired_run_difference(by_name[r2["name"]]["runs"], by_name[best["name"]]["runs"])
            rec["margin_interval"] = None if diff is None else diff.to_dict()
            # separated: the paired interval of (runner-up - best) lies above 0
            rec["separated"] = bool(diff is not None and diff.n > 1 and diff.low > 0.0)
        rec["basis"] = "eligible" if len(ok) > 1 else "only eligible"
    else:
        rec["basis"] = "none eligible"
        if ranking:
            rec["best_ineligible"] = ranking[0]["name"]
            rec["best_ineligible_score"] = ranking[0]["score"]
    return ranking, rec


def paired_run_difference(a: list[dict], b: list[dict]) -> Estimate | None:
    """Mean over the paired runs (same scenario and speed, same seed and
    noise) of a's colour-mean RMS error minus b's, with its 95 % interval
    over the runs (each scenario and speed one replicate)."""
    def key(r: dict) -> tuple:
        return (r["scenario"], round(number(r["speed"]), 9) if math.isfinite(number(r["speed"]))
                else "ramp")

    def score(r: dict) -> float:
        return float(np.mean([c["rms_error"] for c in r["colours"]]))

    bb = {key(r): r for r in b if not r["harris"] and r["colours"]}
    diffs = [score(r) - score(bb[key(r)]) for r in a
             if not r["harris"] and r["colours"] and key(r) in bb]
    diffs = [d for d in diffs if math.isfinite(d)]
    return t_interval(diffs) if diffs else None


def _nan_last(x: float) -> float:
    return x if math.isfinite(x) else math.inf


def _harris(plant: Plant, lps: dict, rows: list[dict]) -> dict | None:
    v = plant.line.nominal_speed
    name = "tension-noise" + HARRIS_SUFFIX
    if not any(r["scenario"] == name for r in rows):
        return None
    try:
        mv = minimum_variance_bound(plant, v)  # on the press of the Harris run (blade off)
    except ArithmeticError as err:
        return {"speed": v, "scenario": name, "error": str(err)}
    table = harris_table(rows, plant, v, mv)
    out = {"speed": v, "scenario": name,
            "definition": "variance of the true registration error at the register-mark "
                          "instants on tension-noise with the doctor blade off (after 20 s), "
                          "over the minimum-variance benchmark: the variance the H2-optimal "
                          "(cheap-control LQG) controller of the delay-augmented plant reaches "
                          "against the scenario's tension noise (its continuous process lifted "
                          "exactly to the repeat rate) with the press's sensor noise "
                          "(regctl.harris); 1 is the limit of linear control (per colour it "
                          "can dip below 1: the benchmark minimises the sum over colours), "
                          "lower is better",
            "bound": [{"unit": k, "mv_variance": b["mv_variance"],
                       "mv_rms": math.sqrt(b["mv_variance"]),
                       "classical_variance": b["classical_variance"],
                       "delay_samples": b["delay_samples"],
                       "first_response_samples": b["first_response_samples"],
                       "disturbance_first_samples": b["disturbance_first_samples"],
                       "open_loop_variance": b["open_loop_variance"]}
                      for k, b in sorted(mv.items())],
            "rows": table, "target": harris_target(table)}
    if plant.servo is not None and (plant.servo.master_jitter > 0
                                    or plant.servo.encoder_resolution > 0):
        out["note"] = (
            "electronic line shaft: the runs also carry the virtual master's angle jitter "
            f"({plant.servo.master_jitter:.3g} rad RMS) and the encoders' quantisation "
            f"(step {plant.servo.encoder_resolution:.3g} rad), noise inputs the simulator "
            "draws and the linear plants (so the benchmark) leave out; they add a floor of "
            "white register noise no controller at the repeat rate can remove (about 0.35 "
            "µm RMS per colour on press8_els, docs/harris.md), so the index overstates "
            "the distance from the benchmark by that floor's variance")
    return out


# ------------------------------------------------------------------- assemble
def assemble(*, plant: Plant, specs, docs: dict, lps: dict, runs: dict, linear: dict,
             figures: dict, scenarios, run_speeds, settings, command: str, timing: dict,
             linear_duration: float, checks: dict | None = None,
             interaction: dict | None = None, **_ignored: Any) -> dict:
    """The summary of a finished pipeline (see the module docstring)."""
    strategies = []
    for spec in specs:
        s = strategy_summary(spec, docs[spec.name], linear[spec.name], runs[spec.name],
                             figures.get(spec.name, {}), scenarios,
                             timing["design_s"].get(spec.name, math.nan))
        s["gains_file"] = f"gains/{safe_name(spec.name)}.json"
        strategies.append(s)
    ol_runs = _runs_of(order_runs(runs["open-loop"], scenarios))
    ol_score = _score(ol_runs)
    ranking, rec = recommend(strategies, ol_score)
    rows = [row for name in ["open-loop", *(s.name for s in specs)]
            for r in order_runs(runs[name], scenarios) for row in r["rows"]]
    prov = provenance(plant, None, command)
    import matplotlib

    prov["matplotlib"] = matplotlib.__version__
    prov.pop("design_source", None)
    prov["designs"] = [{"name": s.name, "source": s.source,
                        "sha256": docs[s.name]["provenance"].get("design_sha256")}
                       for s in specs]
    return {
        "format": REPORT_FORMAT,
        "title": f"Registration control report: {plant.name}",
        "units": "SI: m, s, m/s, N, rad/s; phase margins in deg",
        "plant": press_summary(plant, lps, run_speeds),
        "settings": {
            "scenarios": [{"name": sc.name, "duration": sc.duration, "reason": sc.reason,
                           "description": get_scenario(sc.name).description}
                          for sc in scenarios],
            "speeds": list(run_speeds), "seed": settings.seed,
            "linear_duration": linear_duration, "workers": timing["workers"],
        },
        "strategies": strategies,
        "open_loop": {"runs": ol_runs, "score": ol_score,
                      "runs_figure": figures.get("open-loop", {}).get("runs")},
        "comparison": {"metric": METRIC, "ranking": ranking, "recommendation": rec,
                       "table": comparison_table(runs, ["open-loop", *(s.name for s in specs)],
                                                 scenarios),
                       "figure": figures.get("comparison", {}).get("comparison"),
                       "harris": _harris(plant, lps, rows), "targets": targets(rows),
                       "rows": rows, **(checks or {})},
        "interaction": interaction,
        "provenance": prov,
        "timing": timing,
    }

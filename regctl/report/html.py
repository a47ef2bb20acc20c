"""The report page: one self-contained ``index.html`` rendered from the summary.

Inline CSS, no scripts, figures as PNG files in ``figures/`` beside it: it
reads in any browser from the file system.  Every name that comes from a
user's file (plant, unit labels, design names and descriptions, paths, the
command line) goes through :func:`html.escape`.

Numbers are shown in display units (µm, mm, m/min, %, s) and every numeric
cell names its source: ``data-src`` is the JSON pointer (RFC 6901) of the SI
value in ``summary.json`` and ``data-scale`` the factor to the displayed
unit, so a reader (or a test) can check any cell against the file.
"""

from __future__ import annotations

import math
from html import escape
from typing import Any

from .summary import MARGIN_COLUMNS, number

UM, MM, MPM, PCT = 1e6, 1e3, 60.0, 100.0

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0;color:#1d2430;
background:#fff;line-height:1.45}
main{max-width:1180px;margin:0 auto;padding:1.2em 1.6em 4em}
header{background:#1f3b57;color:#fff;padding:1.4em 1.6em}
header h1{margin:0 0 .2em;font-size:1.7em}
header p{margin:.1em 0;opacity:.9}
h2{border-bottom:2px solid #1f3b57;padding-bottom:.2em;margin-top:2.2em}
h3{margin-top:1.6em;color:#1f3b57}
table{border-collapse:collapse;margin:.6em 0 1.2em;font-size:.86em}
th,td{border:1px solid #c9d1dc;padding:.25em .55em;vertical-align:top}
th{background:#eef2f7;text-align:left}
td.num{text-align:right;font-variant-numeric:tabular-nums;white-space:nowrap}
.pass{color:#126b2f;font-weight:600}.fail{color:#b3121f;font-weight:700}
.box{border:2px solid #1f3b57;border-radius:6px;padding:.8em 1.1em;background:#f4f8fc;
margin-top:1em}
.box h2{margin-top:.2em}
.box p{margin:.3em 0}
.note{color:#4a5563;font-size:.9em}
figure{margin:1em 0}figure img{max-width:100%;border:1px solid #dde3ea}
figcaption{font-size:.85em;color:#4a5563}
nav ul{columns:2;padding-left:1.2em}
.scroll{overflow-x:auto}
code{background:#f1f3f6;padding:0 .25em;border-radius:3px}
"""


def fmt(value: Any, scale: float = 1.0, sig: int = 3, strip: bool = False) -> str:
    """``value * scale`` with ``sig`` significant digits (no exponent between
    1e-3 and 1e6, integers as integers); ``–`` for a missing value, ``∞`` for
    infinity.  ``strip`` drops trailing zeros (parameter tables)."""
    if isinstance(value, int) and not isinstance(value, bool) and scale == 1.0:
        return str(value)
    x = number(value)
    if math.isnan(x):
        return "–"
    if math.isinf(x):
        return "∞" if x > 0 else "−∞"
    y = x * scale
    if y == 0:
        return "0"
    a = abs(y)
    if a >= 1e6 or a < 1e-3:
        mant, _, exp = f"{y:.{sig - 1}e}".partition("e")
        mant = mant.rstrip("0").rstrip(".") if "." in mant else mant
        return f"{mant}e{int(exp)}"
    if a >= 10 ** sig:
        return f"{y:.0f}"
    decimals = max(0, sig - 1 - math.floor(math.log10(a)))
    text = f"{y:.{decimals}f}"
    return text.rstrip("0").rstrip(".") if strip and "." in text else text


class _Page:
    """Helpers that keep every number tied to its place in the summary."""

    def __init__(self, summary: dict):
        self.s = summary

    def get(self, ptr: str) -> Any:
        node: Any = self.s
        for part in ptr.split("/")[1:]:
            part = part.replace("~1", "/").replace("~0", "~")
            node = node[int(part)] if isinstance(node, list) else node[part]
        return node

    def td(self, ptr: str, scale: float = 1.0, sig: int = 3, strip: bool = False) -> str:
        return (f'<td class="num" data-src="{escape(ptr)}" data-scale="{scale:g}">'
                f"{fmt(self.get(ptr), scale, sig, strip)}</td>")

    def span(self, ptr: str, scale: float = 1.0, sig: int = 3, strip: bool = False) -> str:
        return (f'<span class="num" data-src="{escape(ptr)}" data-scale="{scale:g}">'
                f"{fmt(self.get(ptr), scale, sig, strip)}</span>")


def _held(p: _Page) -> str:
    """What open loop means on this press: its register actuators held still."""
    if p.s.get("plant", {}).get("register_actuator") == "phase":
        return "cylinder phases held on the master, compensators still"
    return "compensators held still"


def _yes(flag: bool, yes: str = "pass", no: str = "FAIL") -> str:
    return f'<span class="pass">{yes}</span>' if flag else f'<span class="fail">{no}</span>'


def _fig(file: str | None, caption: str) -> str:
    if not file:
        return ""
    return (f'<figure><img src="figures/{escape(file)}" alt="{escape(caption)}">'
            f"<figcaption>{escape(caption)}</figcaption></figure>")


def _speed_label(v: Any) -> str:
    x = number(v)
    return "ramp" if not math.isfinite(x) else f"{60 * x:.0f} m/min"


# ----------------------------------------------------------------- sections
def _recommendation(p: _Page) -> str:
    c = "/comparison/recommendation"
    rec = p.get(c)
    metric = p.get("/comparison/metric")
    if rec["name"] is None:
        worst = rec.get("best_ineligible")
        text = ("<p><b>No strategy can be recommended:</b> none qualifies "
                f"({escape(metric['eligibility'])}).</p>")
        if worst is not None:
            text += (f"<p>The lowest {escape(metric['name'])} is that of "
                     f"<b>{escape(worst)}</b>, {p.span(c + '/best_ineligible_score', UM)} µm; "
                     "see the ranking for what each strategy misses.</p>")
        return f'<section id="recommendation" class="box"><h2>Recommendation</h2>{text}</section>'
    text = (f"<p><b>Use {escape(rec['name'])}.</b> Of the strategies that qualify "
            f"({escape(metric['eligibility'])}), it has the lowest {escape(metric['name'])}: "
            f"{p.span(c + '/score', UM)} µm")
    if math.isfinite(number(rec.get("vs_open_loop"))):
        text += (f"; change against {_held(p)} "
                 f"({p.span(c + '/open_loop_score', UM)} µm): "
                 f"{p.span(c + '/vs_open_loop', PCT)} %")
    text += ".</p>"
    if rec["runner_up"] is not None:
        text += (f"<p>Runner-up: <b>{escape(rec['runner_up'])}</b>, "
                 f"{p.span(c + '/runner_up_score', UM)} µm, i.e. "
                 f"{p.span(c + '/margin', UM)} µm "
                 f"({p.span(c + '/margin_relative', PCT)} %) more.")
        mi = rec.get("margin_interval")
        if mi is not None and mi["n"] > 1:
            verdict = ("The two are separated" if rec.get("separated") else
                       "<b>The two are not separated</b>")
            text += (f" {verdict}: the runner-up's excess over the paired runs (same "
                     f"scenario, speed and noise) is {p.span(c + '/margin_interval/mean', UM)} "
                     f"± {p.span(c + '/margin_interval/half_width', UM)} µm "
                     f"({100 * mi['level']:.0f} % interval over {mi['n']} runs, one seed).")
        text += "</p>"
    else:
        text += "<p>It is the only strategy that qualifies.</p>"
    text += (f'<p class="note">Metric: {escape(metric["description"])}. Gains to load: '
             f'<code>{escape(_gains_file(p, rec["name"]))}</code>.</p>')
    return f'<section id="recommendation" class="box"><h2>Recommendation</h2>{text}</section>'


def _gains_file(p: _Page, name: str) -> str:
    for s in p.s["strategies"]:
        if s["name"] == name:
            return s["gains_file"]
    return ""


def _comparison(p: _Page) -> str:
    out = ['<section id="comparison"><h2>Comparison of the strategies</h2>']
    metric = p.get("/comparison/metric")
    out.append(f"<p>Ranked by the {escape(metric['name'])} ({escape(metric['description'])});"
               f" strategies that do not qualify ({escape(metric['eligibility'])}) rank after "
               "those that do.</p>")
    out.append('<div class="scroll"><table><tr><th>rank</th><th>strategy</th>'
               "<th>mean RMS error [µm]</th><th>against open loop [%]</th>"
               "<th>robustness targets</th><th>limit violations</th><th>MPC/solver fallbacks"
               "</th><th>qualifies</th></tr>")
    index = {s["name"]: i for i, s in enumerate(p.s["strategies"])}
    for j, r in enumerate(p.get("/comparison/ranking")):
        i = index[r["name"]]
        s = p.s["strategies"][i]
        why = "; ".join(r["reasons"])
        out.append(
            f"<tr><td class=\"num\">{r['rank']}</td><td>{escape(r['name'])}</td>"
            f"{p.td(f'/comparison/ranking/{j}/score', UM)}"
            f"{p.td(f'/comparison/ranking/{j}/vs_open_loop', PCT)}"
            f"<td>{_yes(s['spec_met'], 'all met', 'not met')}</td>"
            f"{p.td(f'/strategies/{i}/violations')}{p.td(f'/strategies/{i}/fallbacks')}"
            f"<td>{_yes(r['eligible'], 'yes', 'no: ' + escape(why))}</td></tr>")
    out.append('<tr><td></td><td>open loop (compensators held)</td>'
               f"{p.td('/open_loop/score', UM)}<td></td><td></td><td></td><td></td><td></td>"
               "</tr></table></div>")
    t = p.get("/comparison/table")
    if t["runs"]:
        out.append("<h3>Per run</h3><p>Mean RMS over colours / largest peak over colours, "
                   "µm.</p><div class=\"scroll\"><table><tr><th>strategy</th>"
                   + "".join(f"<th>{escape(lab)}</th>" for lab in t["runs"]) + "</tr>")
        for a, name in enumerate(t["strategies"]):
            cells = "".join(
                f"<td class=\"num\">{p.span(f'/comparison/table/rms/{a}/{b}', UM)} / "
                f"{p.span(f'/comparison/table/peak/{a}/{b}', UM)}</td>"
                for b in range(len(t["runs"])))
            out.append(f"<tr><td>{escape(name)}</td>{cells}</tr>")
        out.append("</table></div>")
    out.append(_fig(p.get("/comparison/figure"), "Mean RMS and largest peak registration "
                                                  "error of every strategy in every run"))
    out.append(_fig(p.get("/open_loop/runs_figure"), f"Open loop ({_held(p)}): "
                                                     "registration error in every run"))
    out.append(_harris(p))
    out.append(_targets(p))
    out.append(_ramp_bound(p))
    out.append(_cross_model(p))
    out.append("</section>")
    return "".join(out)


def _ptr(key: str) -> str:
    """A key as one JSON-pointer step."""
    return key.replace("~", "~0").replace("/", "~1")


def _ramp_bound(p: _Page) -> str:
    bounds = p.s["comparison"].get("ramp_bound")
    if not bounds:
        return ""
    out = ["<h3>The speed ramp against its lower bound</h3><p>The least mean peak error any "
           "compensator can reach on the ramp, for controllers that learn of it when the "
           "drive announces it (<code>regctl ramp-bound</code>; it is computed without "
           "sensor noise, which the runs here have), and every design on the same ramp "
           "under the bound's conditions.</p>"]
    for i, e in enumerate(bounds):
        base = f"/comparison/ramp_bound/{i}"
        out.append(f"<p>{escape(e['conditions'])}: bound {p.span(base + '/bound_m', UM)} µm "
                   f"(its commands replayed on the nonlinear press "
                   f"{p.span(base + '/replayed_m', UM)} µm).</p>")
        out.append("<table><tr><th>strategy</th><th>mean peak [µm]</th>"
                   "<th>achieved / bound</th></tr>")
        for name in e["strategies"]:
            q = f"{base}/strategies/{_ptr(name)}"
            out.append(f"<tr><td>{escape(name)}</td>{p.td(q + '/mean_peak/mean', UM)}"
                       f"{p.td(q + '/ratio/mean')}</tr>")
        out.append("</table>")
        if "best" in e:
            out.append(f"<p>Best: {escape(e['best'])}, {p.span(base + '/best_ratio')} x the "
                       f"bound (target ≤ {p.span(base + '/target_ratio')}: "
                       f"{_yes(e['within_target'], 'met', 'not met')}).</p>")
    return "".join(out)


def _cross_model(p: _Page) -> str:
    x = p.s["comparison"].get("cross_model")
    if not x:
        return ""
    out = [f"<h3>On the other registration model</h3><p>Every design's mean peak error "
           f"over colours, on this press's model ({escape(x['press_model'])}) and on the "
           f"same press under the other ({escape(x['other_model'])}; eq19: the differential "
           "strain of eq 1/19, material: exact material tracking), same gains, same seed, "
           "nominal speed; so that no recommendation rests on one model's transient.</p>"]
    for sc, e in x["scenarios"].items():
        base = f"/comparison/cross_model/scenarios/{_ptr(sc)}"
        out.append(f"<p><code>{escape(sc)}</code>: best design {escape(e['best_this_model'])} "
                   f"on {escape(x['press_model'])}, {escape(e['best_other_model'])} on "
                   f"{escape(x['other_model'])}"
                   f"{'' if e['same_best'] else ' (they differ)'}.</p>")
        out.append(f"<table><tr><th>strategy</th><th>{escape(x['press_model'])} [µm]</th>"
                   f"<th>{escape(x['other_model'])} [µm]</th></tr>")
        for name in e["mean_peak_error_m"]:
            q = f"{base}/mean_peak_error_m/{_ptr(name)}"
            out.append(f"<tr><td>{escape(name)}</td>{p.td(q + '/this_model', UM)}"
                       f"{p.td(q + '/other_model', UM)}</tr>")
        out.append("</table>")
    return "".join(out)


def _interaction(p: _Page) -> str:
    x = p.s.get("interaction")
    if not x:
        return ""
    out = ['<section id="interaction"><h2>Interaction between units</h2>',
           "<p>How strongly the units interact, from the linear plants at the minimum, "
           "nominal and maximum speed (<code>regctl interaction</code>): the relative gain "
           "array Λ(jω) = G ∘ (G⁻¹)ᵀ of the compensator commands to the registers on the "
           "exact-delay frequency response, and the register response of every colour to a "
           "unit step of each compensator on the per-repeat plant (at the mark instants). "
           "The RGA is the identity for a decoupled plant and also for a triangular one, "
           "so the one-way coupling the web carries downstream shows in the step "
           "responses, not in Λ.</p><p><b>Reading</b> (generated from the figures "
           "below):</p><ul>"]
    out += [f"<li>{escape(line)}</li>" for line in x["reading"]]
    out.append("</ul>")
    multi = x["n_units"] > 2
    out.append('<div class="scroll"><table><tr><th>speed [m/min]</th>'
               + ("<th>RGA number, max</th><th>at [Hz]</th><th>RGA number ≥ 1 from [Hz]</th>"
                  "<th>largest off-diagonal |λ|</th><th>smallest |λkk|</th>"
                  "<th>next colour [%]</th><th>the one after [%]</th>" if multi else "")
               + "<th>upstream colours [%]</th><th>own colour, lasting [µm/mm]</th></tr>")
    for i, s in enumerate(x["speeds"]):
        b = f"/interaction/speeds/{i}"
        row = f"<tr>{p.td(b + '/speed', MPM)}"
        if multi:
            row += (p.td(b + "/rga/rga_number_max") + p.td(b + "/rga/rga_number_max_hz")
                    + (p.td(b + "/rga/large_from_hz") if s["rga"].get("large_from_hz")
                       is not None else "<td>never</td>")
                    + p.td(b + "/rga/offdiagonal_max") + p.td(b + "/rga/diagonal_min"))
            for d in ("1", "2"):
                row += (p.td(f"{b}/downstream/by_distance/{d}/ratio", PCT)
                        if d in s["downstream"]["by_distance"] else "<td></td>")
        row += (p.td(b + "/downstream/upstream/ratio", PCT)
                + p.td(b + "/steps/compensator/final/0/0", 1e3) + "</tr>")
        out.append(row)
    out.append("</table></div>")
    out.append(f'<p class="note">Share of the peak a compensator step gives its own colour; '
               f"worst over the units. Computed in {p.span('/interaction/report_seconds')}"
               " s.</p>")
    out.append(_fig(x.get("figure"), "|λkk| and the largest off-diagonal |λ| over frequency "
                                     "per speed; peak |e_m| after a step of compensator k, "
                                     "as a share of colour k's"))
    out.append("</section>")
    return "".join(out)


def _harris(p: _Page) -> str:
    h = p.get("/comparison/harris")
    if not h:
        return ("<h3>Harris index</h3><p class=\"note\">Not computed: the runs include no "
                "<code>tension-noise</code> run at the nominal speed.</p>")
    if "error" in h:
        return ("<h3>Harris index</h3><p class=\"note\">Not computed: the minimum-variance "
                f"benchmark failed ({escape(h['error'])}).</p>")
    units = [b["unit"] for b in h["bound"]]
    out = [f"<h3>Harris index (tension-noise at {_speed_label(h['speed'])})</h3>"
           f"<p>{escape(h['definition'])}.</p><div class=\"scroll\"><table><tr><th></th>"
           + "".join(f"<th>colour {k}</th>" for k in units) + "</tr>"]
    out.append("<tr><th>minimum-variance benchmark (H2), RMS [µm]</th>"
               + "".join(p.td(f"/comparison/harris/bound/{i}/mv_rms", UM)
                         for i in range(len(units))) + "</tr>")
    out.append("<tr><th>classical Harris delay d, command to mark [repeats]</th>"
               + "".join(p.td(f"/comparison/harris/bound/{i}/delay_samples")
                         for i in range(len(units))) + "</tr>")
    by: dict[str, dict[int, int]] = {}
    for j, r in enumerate(h["rows"]):
        by.setdefault(r["strategy"], {})[r["unit"]] = j
    out[0] = out[0].replace("</tr>", "<th>all colours</th></tr>", 1)
    for name, cols in by.items():
        out.append(f"<tr><th>{escape(name)}</th>" + "".join(
            p.td(f"/comparison/harris/rows/{cols[k]}/harris_index") if k in cols else "<td></td>"
            for k in [*units, 0]) + "</tr>")
    out.append("</table></div>")
    if h.get("note"):
        out.append(f"<p class=\"note\">Note: {escape(h['note'])}.</p>")
    t = h.get("target") or {}
    if t:
        out.append(f"<p>Best: <b>{escape(t['best_strategy'])}</b>, "
                   + p.span("/comparison/harris/target/harris_index")
                   + f" over all colours (target ≤ {t['target']:g}: "
                   + ("met" if t["meets_target"] else "<b>not met</b>")
                   + f"; its worst colour, {t['worst_colour']}: "
                   + p.span("/comparison/harris/target/worst_colour_index") + ").</p>")
    return "".join(out)


def _targets(p: _Page) -> str:
    t = p.get("/comparison/targets")
    out = ["<h3>Peak-error targets: tension step and speed ramp</h3><p>Mean peak error over "
           "colours on <code>tension-step</code> and <code>speed-ramp</code>, against the "
           "open loop's as baseline; the best coupled design (LQR/MPC) should cut it by at "
           "least 50 % and beat PID.</p>"]
    if not t["peak_reduction"]:
        return out[0] + '<p class="note">Not computed: those runs are not in this report.</p>'
    out.append("<table><tr><th>scenario</th><th>best coupled</th><th>reduction [%]</th>"
               "<th>≥ 50 %</th><th>beats PID</th></tr>")
    for sc, e in t["peak_reduction"].items():
        ptr = f"/comparison/targets/peak_reduction/{sc.replace('~', '~0').replace('/', '~1')}"
        if "best_coupled" not in e:
            out.append(f"<tr><td>{escape(sc)}</td><td colspan=\"4\">no coupled design</td></tr>")
            continue
        out.append(f"<tr><td>{escape(sc)}</td><td>{escape(e['best_coupled'])}</td>"
                   f"{p.td(ptr + '/reduction_vs_open_loop', PCT)}"
                   f"<td>{_yes(e['meets_50_percent'], 'yes', 'no')}</td>"
                   f"<td>{_yes(e.get('beats_pid', False), 'yes', 'no') if 'beats_pid' in e else ''}"
                   "</td></tr>")
    out.append("</table>")
    seeds = next(iter(t["peak_reduction"].values())).get("seeds", [])
    if len(seeds) == 1:
        out.append(f'<p class="note">One seed\'s figures (seed {seeds[0]}): the marks\' and '
                   "load cells' noise moves a closed loop's peaks, by a few µm on a ramp. "
                   "<code>regctl compare ... --seeds 0-5</code> runs every seed on the same "
                   "noise for every strategy and gives the mean with each seed's figure.</p>")
    return "".join(out)


def _press(p: _Page) -> str:
    pl = p.get("/plant")
    out = [f'<section id="press"><h2>The press: {escape(pl["name"])}</h2>',
           f"<p>{escape(pl['description'])}</p>",
           f"<p class=\"note\">Plant file {escape(pl['source'])}, sha256 "
           f"<code>{escape(pl['sha256'])}</code>. {pl['n_units']} print units.</p>"]
    sp = pl["speeds"]
    out.append("<h3>Operating speeds</h3><table><tr><th>minimum</th><th>nominal</th>"
               "<th>maximum</th><th>linearised at</th><th>closed-loop runs at</th></tr><tr>"
               f"{p.td('/plant/speeds/min', MPM)}{p.td('/plant/speeds/nominal', MPM)}"
               f"{p.td('/plant/speeds/max', MPM)}<td>"
               + ", ".join(fmt(v, MPM) for v in sp["linearised"]) + "</td><td>"
               + ", ".join(fmt(v, MPM) for v in sp["runs"]) + " (and the speed ramp)</td></tr>"
               "</table><p class=\"note\">Speeds in m/min.</p>")
    out.append("<h3>Transport delays per speed</h3><p>From the linear plants, sampled once "
               "per print repeat: τ1 the web travel from cylinder k−1 to k, τ2 from the "
               "compensator of colour k to its cylinder.</p><div class=\"scroll\"><table>"
               "<tr><th>speed [m/min]</th><th>repeat [s]</th><th>blade line [Hz]</th>"
               + "".join(f"<th>colour {c['unit']}: τ1 / τ2 [s]</th>"
                         for c in pl["delays"][0]["colours"]) + "</tr>")
    for i, d in enumerate(pl["delays"]):
        cells = "".join(
            f"<td class=\"num\">{p.span(f'/plant/delays/{i}/colours/{j}/tau1')} / "
            f"{p.span(f'/plant/delays/{i}/colours/{j}/tau2')}</td>"
            for j in range(len(d["colours"])))
        out.append(f"<tr>{p.td(f'/plant/delays/{i}/speed', MPM)}"
                   f"{p.td(f'/plant/delays/{i}/sample_time')}"
                   f"{p.td(f'/plant/delays/{i}/blade_frequency')}{cells}</tr>")
    c0 = pl["delays"][0]["colours"]
    out.append("</table></div><p class=\"note\">In repeats the delays do not change with "
               "speed: τ1 = " + ", ".join(p.span(f"/plant/delays/0/colours/{j}/tau1_samples")
                                          for j in range(len(c0)))
               + "; τ2 = " + ", ".join(p.span(f"/plant/delays/0/colours/{j}/tau2_samples")
                                       for j in range(len(c0))) + " repeats.</p>")
    out.append("<h3>Parameters</h3>")
    for si, sec in enumerate(pl["sections"]):
        out.append(f"<table><tr><th colspan=\"3\">{escape(sec['title'])}</th></tr>")
        for pi, prm in enumerate(sec["parameters"]):
            out.append(_param_row(p, f"/plant/sections/{si}/parameters/{pi}", prm))
        out.append("</table>")
    labels = next((r["values"] for r in pl["units"] if r["key"] == "label"), None)
    out.append('<h3>Print units</h3><div class="scroll"><table><tr><th>parameter</th>'
               "<th>unit</th>" + "".join(
                   f"<th>{i + 1}{' (' + escape(str(lab)) + ')' if labels else ''}</th>"
                   for i, lab in enumerate(labels or range(pl["n_units"]))) + "</tr>")
    for ri, row in enumerate(pl["units"]):
        if row["key"] in ("label", "number"):
            continue
        scale, unit = _display(row["unit"])
        cells = "".join(
            p.td(f"/plant/units/{ri}/values/{j}", scale, 4, True) if isinstance(v, (int, float))
            else f"<td>{escape(str(v))}</td>" for j, v in enumerate(row["values"]))
        out.append(f"<tr><td>{escape(row['key'])}</td><td>{escape(unit)}</td>{cells}</tr>")
    out.append("</table></div>")
    out.append("<h3>Effects modelled</h3><table><tr><th>effect</th><th>on</th><th>units</th>"
               "<th>parameters</th></tr>")
    for ei, e in enumerate(pl["effects"]):
        prm = "; ".join(
            f"{escape(q['key'])} = "
            + p.span(f"/plant/effects/{ei}/parameters/{qi}/value", _display(q["unit"])[0], 4,
                     True)
            + f" {escape(_display(q['unit'])[1])}" for qi, q in enumerate(e["parameters"]))
        out.append(f"<tr><td>{escape(e['id'])}</td><td>{_yes(e['enabled'], 'on', 'off')}</td>"
                   f"<td>{', '.join(str(u) for u in e['units'])}</td><td>{prm}</td></tr>")
    out.append("</table></section>")
    return "".join(out)


def _display(unit: str) -> tuple[float, str]:
    """Display factor and unit name of an SI unit in the parameter tables."""
    return {"m/s": (MPM, "m/min")}.get(unit, (1.0, unit))


def _param_row(p: _Page, ptr: str, prm: dict) -> str:
    scale, unit = _display(prm["unit"])
    if prm["unit"] == "m" and abs(number(prm["value"])) < 1e-3:
        scale, unit = UM, "µm"
    cell = (p.td(ptr + "/value", scale, 4, True) if isinstance(prm["value"], (int, float))
            else f"<td>{escape(str(prm['value']))}</td>")
    return f"<tr><td>{escape(prm['key'])}</td>{cell}<td>{escape(unit)}</td></tr>"


def _column(key: str, gain_units: dict, nested: bool) -> tuple[float, str]:
    """Display factor and unit of a gains-table column (``gain_units`` names
    the units of the top-level gains only)."""
    last = key.rsplit(".", 1)[-1]
    if "speed" in last:
        return MPM, "m/min"
    if last.endswith("_s"):
        return 1.0, "s"
    if last == "phase_margin":
        return 1.0, "deg"
    return 1.0, "" if nested else gain_units.get(last, "")


def _strategy(p: _Page, i: int) -> str:
    base = f"/strategies/{i}"
    s = p.get(base)
    name = escape(s["name"])
    out = [f'<section id="s-{i}"><h2>Strategy {name} ({escape(s["strategy"])})</h2>',
           f"<p>{escape(s['description'])}</p><p class=\"note\">Design file "
           f"{escape(s['source'])}; gains file <code>{escape(s['gains_file'])}</code>; "
           f"designed in {fmt(s['design_time_s'])} s.</p>"]
    t = s["targets"]
    out.append("<p>Robustness targets at every design speed: Ms ≤ "
               + p.span(base + "/targets/ms_max") + ", phase margin ≥ "
               + p.span(base + "/targets/pm_min_deg") + " deg, gain margin ≥ "
               + p.span(base + "/targets/gm_min") + ", delay margin ≥ "
               + p.span(base + "/targets/dm_min_s") + " s: "
               + _yes(s["spec_met"], "all met", "NOT MET") + ".</p>" if t else "")
    if s["unmet"]:
        out.append("<ul>" + "".join(f"<li class=\"fail\">{escape(u)}</li>" for u in s["unmet"])
                   + "</ul>")
    # gains
    out.append("<h3>Gains per speed</h3>")
    for gi, g in enumerate(s["gains"]):
        if g["group"]:
            out.append(f"<p><b>{escape(g['group'])}</b></p>")
        per_unit = any(r["unit"] is not None for r in g["rows"])
        head = "<tr><th>speed [m/min]</th>" + ("<th>colour</th>" if per_unit else "")
        for c in g["columns"]:
            scale, unit = _column(c, s["gain_units"], bool(g["group"]))
            short = unit if len(unit) <= 12 else ""  # long ones are in the units note
            head += f"<th>{escape(c)}{' [' + escape(short) + ']' if short else ''}</th>"
        out.append(f'<div class="scroll"><table>{head}</tr>')
        for ri, r in enumerate(g["rows"]):
            row = f"<tr>{p.td(f'{base}/gains/{gi}/rows/{ri}/speed', MPM)}"
            if per_unit:
                row += p.td(f"{base}/gains/{gi}/rows/{ri}/unit")
            for c in g["columns"]:
                scale, _ = _column(c, s["gain_units"], bool(g["group"]))
                ptr = f"{base}/gains/{gi}/rows/{ri}/values/{c.replace('~', '~0')}"
                row += p.td(ptr, scale, 4, True) if c in r["values"] else "<td></td>"
            out.append(row + "</tr>")
        out.append("</table></div>")
    if s["matrices"]:
        out.append("<p class=\"note\">Matrices (in the gains file): " + ", ".join(
            f"{escape(m['name'])} {'×'.join(str(d) for d in m['shape'])}"
            for m in s["matrices"]) + ".</p>")
    if s["gain_units"]:
        out.append("<p class=\"note\">Units: " + "; ".join(
            f"{escape(k)}: {escape(v)}" for k, v in s["gain_units"].items()) + ".</p>")
    for k, v in s["notes"].items():
        out.append(f"<p class=\"note\">{escape(k)}: {escape(v)}</p>")
    # margins
    out.append("<h3>Robustness margins</h3><p>Loop-at-a-time at the plant, exact delays "
               "(the design's own figures, from the gains file).</p><div class=\"scroll\">"
               "<table><tr><th>speed [m/min]</th><th>colour</th>"
               + "".join(f"<th>{escape(lab)}{' [' + u + ']' if u else ''}</th>"
                         for _, lab, u in MARGIN_COLUMNS) + "<th>targets</th></tr>")
    for mi, m in enumerate(s["margins"]):
        cells = "".join(p.td(f"{base}/margins/{mi}/{key}") for key, _, _ in MARGIN_COLUMNS)
        failed = [n for n, c in m["checks"].items() if not c["met"]]
        verdict = _yes(m["pass"], "pass", "FAIL: " + ", ".join(escape(f) for f in failed))
        out.append(f"<tr>{p.td(f'{base}/margins/{mi}/speed', MPM)}"
                   f"{p.td(f'{base}/margins/{mi}/unit')}{cells}<td>{verdict}</td></tr>")
    out.append("</table></div>")
    for wi, wl in enumerate(s["whole_loop"]):
        vals = ", ".join(f"{escape(k)} = {p.span(f'{base}/whole_loop/{wi}/values/{k}')}"
                         for k in wl["values"])
        checks = ", ".join(f"{escape(c)}: {_yes(all(x['met'] for x in v.values()))}"
                           for c, v in wl["checks"].items())
        out.append(f"<p>At {_speed_label(wl['speed'])} (whole loop): {vals}"
                   f"{'; ' + checks if checks else ''}.</p>")
    # loops
    out.append("<h3>Loop transfer, sensitivity and Nyquist plots</h3>")
    if s["loop_exposed"]:
        out.append(f"<p class=\"note\">The plotted loops reproduce the design's margins to a "
                   f"relative {fmt(s['loop_check'], 1.0, 2)}.</p>")
        for sp in s["speeds"]:
            out.append(_fig(sp["loop_figure"], f"{s['name']} at {_speed_label(sp['speed'])}: "
                            "Bode, Nyquist, |S| and |T| of every colour"))
    else:
        out.append(f"<p class=\"note\">Strategy <code>{escape(s['strategy'])}</code> does not "
                   "expose its loop transfer (no <code>loop</code> on its registry entry), so "
                   "there are no frequency-response plots; the margins above are its "
                   "design's own.</p>")
    # linear
    out.append("<h3>Linear disturbance responses</h3><p>The run-time controller on the "
               "per-repeat linear plant (" + p.span("/settings/linear_duration")
               + " s of the <code>tension-step</code> scenario, +5 % infeed tension; no blade "
               "torque, no sensor noise): peak registration error after the step [µm], "
               "compensators held → this controller.</p><div class=\"scroll\"><table>"
               "<tr><th>speed [m/min]</th>"
               + "".join(f"<th>colour {c['unit']}</th>" for c in s["speeds"][0]["linear"])
               + "</tr>")
    for si, sp in enumerate(s["speeds"]):
        cells = "".join(
            f"<td class=\"num\">{p.span(f'{base}/speeds/{si}/linear/{j}/peak_open', UM)} → "
            f"{p.span(f'{base}/speeds/{si}/linear/{j}/peak_closed', UM)}</td>"
            for j in range(len(sp["linear"])))
        out.append(f"<tr>{p.td(f'{base}/speeds/{si}/speed', MPM)}{cells}</tr>")
    out.append("</table></div>")
    out.append(_fig(s["linear_figure"], f"{s['name']}: linear tension-step responses"))
    # nonlinear
    out.append(_runs(p, base, s["runs"]))
    out.append(_fig(s["runs_figure"], f"{s['name']}: registration error and compensator "
                                      "position in every run"))
    out.append("</section>")
    return "".join(out)


def _runs(p: _Page, base: str, runs: list[dict]) -> str:
    out = ["<h3>Nonlinear closed-loop runs</h3><div class=\"scroll\"><table><tr>"
           "<th>run</th><th>colour</th><th>peak error [µm]</th><th>RMS error [µm]</th>"
           "<th>settling [s]</th><th>travel [mm]</th><th>max rate [mm/s]</th>"
           "<th>stroke used [%]</th><th>rate used [%]</th><th>time at rate limit [%]</th>"
           "<th>violations</th><th>linear model: peak / RMS [µm]</th></tr>"]
    for ri, r in enumerate(runs):
        label = f"{escape(r['scenario'])}, {_speed_label(r['speed'])}, {fmt(r['duration'])} s"
        if r["status"] != "ok":
            out.append(f"<tr><td>{label}</td><td colspan=\"11\" class=\"fail\">"
                       f"{escape(r['status'])}</td></tr>")
            continue
        for ci in range(len(r["colours"])):
            q = f"{base}/runs/{ri}/colours/{ci}"
            out.append(
                f"<tr><td>{label if ci == 0 else ''}</td>"
                f"<td class=\"num\">{r['colours'][ci]['unit']}</td>"
                f"{p.td(q + '/peak_error', UM)}{p.td(q + '/rms_error', UM)}"
                f"{p.td(q + '/settling_time')}{p.td(q + '/travel', MM)}"
                f"{p.td(q + '/max_rate', MM)}{p.td(q + '/stroke_use', PCT)}"
                f"{p.td(q + '/rate_use', PCT)}{p.td(q + '/time_at_rate_limit', PCT)}"
                f"{p.td(q + '/violations')}<td class=\"num\">"
                f"{p.span(q + '/linear_peak_error', UM)} / {p.span(q + '/linear_rms_error', UM)}"
                "</td></tr>")
    out.append("</table></div>")
    act = [(ri, r) for ri, r in enumerate(runs) if r["controller"]]
    if act:
        out.append("<p>What the controller reports about its own work (MPC constraint "
                   "activity):</p><table><tr><th>run</th><th>fallbacks</th><th>solves</th>"
                   "<th>solver statuses</th><th>median solve [ms]</th><th>p99 solve [ms]</th>"
                   "</tr>")
        for ri, r in act:
            c = r["controller"]
            q = f"{base}/runs/{ri}/controller"
            st = ", ".join(f"{escape(k)}: {v}" for k, v in c.get("statuses", {}).items())
            out.append(
                f"<tr><td>{escape(r['scenario'])}, {_speed_label(r['speed'])}</td>"
                + (p.td(q + "/fallbacks") if "fallbacks" in c else "<td></td>")
                + (p.td(q + "/solves") if "solves" in c else "<td></td>")
                + f"<td>{st}</td>"
                + (p.td(q + "/solve_time_median_s", MM) if "solves" in c else "<td></td>")
                + (p.td(q + "/solve_time_p99_s", MM) if "solves" in c else "<td></td>")
                + "</tr>")
        out.append("</table>")
    return "".join(out)


def _settings(p: _Page) -> str:
    st = p.get("/settings")
    out = ['<section id="runs"><h2>How the closed-loop runs were made</h2>',
           f"<p>Every strategy and open loop ({_held(p)}) run every scenario "
           "on the nonlinear press, seed " + p.span("/settings/seed")
           + ", at " + ", ".join(_speed_label(v) for v in st["speeds"])
           + " (the speed ramp spans its own range). Durations are chosen per press:</p>"
           "<table><tr><th>scenario</th><th>what happens</th><th>duration [s]</th>"
           "<th>why</th></tr>"]
    for i, sc in enumerate(st["scenarios"]):
        out.append(f"<tr><td>{escape(sc['name'])}</td><td>{escape(sc['description'])}</td>"
                   f"{p.td(f'/settings/scenarios/{i}/duration')}<td>{escape(sc['reason'])}"
                   "</td></tr>")
    out.append("</table><p class=\"note\">Errors are the true registration error of each "
               "colour against the previous one (what lands on the product), from the "
               "disturbance onset; settling: until |e| stays within max(10 % of the peak, "
               "20 µm); travel: total compensator path; violations: samples beyond the stroke "
               "or rate limit.</p></section>")
    return "".join(out)


def _provenance(p: _Page) -> str:
    pr = p.get("/provenance")
    rows = "".join(f"<tr><th>{escape(str(k))}</th><td>{escape(str(v))}</td></tr>"
                   for k, v in pr.items() if not isinstance(v, (dict, list)))
    designs = "".join(f"<tr><th>design {escape(d['name'])}</th><td>{escape(d['source'])} "
                      f"(sha256 {escape(str(d['sha256']))})</td></tr>"
                      for d in pr.get("designs", []))
    return ('<section id="provenance"><h2>Provenance</h2><table>' + rows + designs
            + f"<tr><th>report built in</th><td>{p.span('/timing/total_s')} s with "
            f"{p.span('/timing/workers')} worker process(es)</td></tr></table></section>")


def render(summary: dict) -> str:
    """The page of a report summary (:func:`regctl.report.summary.assemble`)."""
    p = _Page(summary)
    title = escape(summary["title"])
    pl = summary["plant"]
    toc = [("recommendation", "Recommendation"), ("comparison", "Comparison"),
           ("press", "The press")]
    if summary.get("interaction"):
        toc.append(("interaction", "Interaction between units"))
    toc.append(("runs", "How the runs were made"))
    toc += [(f"s-{i}", f"Strategy {s['name']}") for i, s in enumerate(summary["strategies"])]
    toc.append(("provenance", "Provenance"))
    nav = "<nav><ul>" + "".join(f'<li><a href="#{a}">{escape(t)}</a></li>' for a, t in toc) \
        + "</ul></nav>"
    body = [_recommendation(p), nav, _comparison(p), _press(p), _interaction(p), _settings(p)]
    body += [_strategy(p, i) for i in range(len(summary["strategies"]))]
    body.append(_provenance(p))
    prov = summary["provenance"]
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{title}</title><style>{_CSS}</style></head><body>"
            f"<header><h1>{title}</h1><p>{escape(pl['description'])}</p>"
            f"<p>regctl {escape(str(prov['regctl']))}, {escape(str(prov['date']))}</p></header>"
            "<main>" + "".join(body) + "</main></body></html>\n")


def text_summary(summary: dict) -> list[str]:
    """Plain-text lines of the recommendation and the ranking (the PDF's first page)."""
    rec = summary["comparison"]["recommendation"]
    lines = [f"plant {summary['plant']['name']}, regctl {summary['provenance']['regctl']}, "
             f"{summary['provenance']['date']}", ""]
    if rec["name"]:
        lines.append(f"Recommended: {rec['name']} (mean RMS error {fmt(rec['score'], UM)} µm)")
        if rec["runner_up"]:
            lines.append(f"Runner-up:   {rec['runner_up']} ({fmt(rec['runner_up_score'], UM)} "
                         f"µm, +{fmt(rec['margin_relative'], PCT)} %)")
    else:
        lines.append("No strategy meets every robustness target without limit violations.")
    lines += ["", f"{'rank':>4}  {'strategy':<16} {'mean RMS [µm]':>14}  qualifies"]
    for r in summary["comparison"]["ranking"]:
        lines.append(f"{r['rank']:>4}  {r['name'][:16]:<16} {fmt(r['score'], UM):>14}  "
                     + ("yes" if r["eligible"] else "no: " + "; ".join(r["reasons"])))
    lines += ["", f"open loop: {fmt(summary['open_loop']['score'], UM)} µm", "",
              "The HTML report (index.html) has every table; the figures follow."]
    return lines

"""DIR/index.html of a diagnosis: one self-contained page.

Residuals before and after (the validation part shaded), their multitaper
spectra with the detected lines and the machine's kinematic frequencies, the
candidate scores against their calibrated thresholds, the gap table and the
steps.  Figures are PNG embedded as base64; every name from the data or the
plant is HTML-escaped.  This is the only module of regctl.diagnose that
imports matplotlib (its object API with the Agg canvas, no pyplot state).
"""

from __future__ import annotations

import base64
import html
import io
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..model import crank_frequency
from .statistics import multitaper_ftest

if TYPE_CHECKING:  # pragma: no cover
    from .workflow import DiagnosisResult

_CSS = """
body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1100px;color:#222}
h1{font-size:1.5em} h2{font-size:1.2em;margin-top:1.6em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:.5em 0} td,th{border:1px solid #ccc;padding:.2em .5em;
text-align:right} th{background:#f3f3f3} td.l,th.l{text-align:left}
.ok{color:#070}.bad{color:#a00}.verdict{font-size:1.3em;padding:.5em;background:#f6f6ff}
img{max-width:100%} .small{font-size:.85em;color:#555}
"""


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _png(fig: Figure) -> str:
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _fmt(x: Any, digits: int = 4) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        if not math.isfinite(x):
            return "-"
        return f"{x:.{digits}g}"
    return _e(x)


def _scale(unit: str) -> tuple[float, str]:
    """Display scaling: um for registration, N for tensions."""
    return (1e6, "µm") if unit == "m" else (1.0, unit)


def _residual_figure(res: DiagnosisResult) -> str:
    p = res.plots
    n = len(p["names"])
    fig = Figure(figsize=(10, 1.6 * n + 0.5))
    for j in range(n):
        ax = fig.add_subplot(n, 1, j + 1)
        t = p["times"][j]
        s, u = _scale(p["units"][j])
        keep = t >= p["t_burn"]
        for series, lab, col in ((p["before"][j], "before", "#c44"),
                                 (p["after"][j], "after", "#24a")):
            y = series[keep]
            ax.plot(t[keep], s * (y - np.nanmean(y)), lw=0.6, color=col, label=lab)
        ax.axvspan(p["t_split"], t[-1] if len(t) else p["t_split"], color="#eee", zorder=0)
        ax.set_ylabel(f"{p['names'][j]} [{u}]", fontsize=8)
        ax.tick_params(labelsize=7)
        if j == 0:
            ax.legend(fontsize=7, loc="upper right")
            ax.set_title("residual (measured - model); shaded: validation part", fontsize=9)
    fig.axes[-1].set_xlabel("t [s]", fontsize=8)
    return _png(fig)


def _kinematic_lines(res: DiagnosisResult, speed: float) -> dict[str, float]:
    pl = res.original_plant
    out = {"crank": crank_frequency(pl, 1, speed),
           "cylinder revolution": speed / pl.unit(1).circumference}
    return out


def _spectrum_figure(res: DiagnosisResult, speed: float) -> str:
    p = res.plots
    n = len(p["names"])
    fig = Figure(figsize=(10, 1.7 * n + 0.5))
    kin = _kinematic_lines(res, speed)
    for j in range(n):
        ax = fig.add_subplot(n, 1, j + 1)
        t = p["times"][j]
        keep = (t >= p["t_burn"]) & np.isfinite(p["before"][j]) & np.isfinite(p["after"][j])
        s, u = _scale(p["units"][j])
        if keep.sum() < 64:
            continue
        for series, lab, col in ((p["before"][j], "before", "#c44"),
                                 (p["after"][j], "after", "#24a")):
            sp = multitaper_ftest(s * series[keep], p["fs"][j])
            ax.semilogy(sp.f[1:], sp.psd[1:], lw=0.6, color=col, label=lab)
        for _key, diag, col in (("before", res.diagnostics_before, "#c44"),
                               ("after", res.diagnostics_after, "#24a")):
            lines = diag.get(p["names"][j], {}).get("lines", [])
            for ln in lines:
                ax.axvline(ln["frequency"], color=col, lw=0.8, ls=":")
        for label, f in kin.items():
            for m in (1, 2, 3):
                if m * f < 0.5 * p["fs"][j]:
                    ax.axvline(m * f, color="#888", lw=0.5, ls="--" if label == "crank" else "-.")
        ax.set_xscale("log")
        ax.set_ylabel(f"{p['names'][j]} [{u}²/Hz]", fontsize=8)
        ax.tick_params(labelsize=7)
        if j == 0:
            ax.legend(fontsize=7, loc="upper right")
            ax.set_title("multitaper spectra of the residuals; dotted: detected lines; "
                         "grey: crank (--) and cylinder (-.) harmonics", fontsize=9)
    if fig.axes:
        fig.axes[-1].set_xlabel("frequency [Hz]", fontsize=8)
    return _png(fig)


def _score_figure(res: DiagnosisResult) -> str:
    c = sorted(res.candidates, key=lambda s: s.delta_bic)
    fig = Figure(figsize=(8, 0.28 * len(c) + 1.0))
    ax = fig.add_subplot(1, 1, 1)
    y = np.arange(len(c))
    vals = [s.delta_bic for s in c]
    sym = [math.copysign(math.log10(1 + abs(v)), v) for v in vals]
    ax.barh(y, sym, color=["#2a2" if s.detected else "#999" for s in c])
    ax.set_yticks(y, [s.label for s in c], fontsize=7)
    ax.invert_yaxis()
    thr = min(s.threshold for s in c) if c else -10.0
    ax.axvline(-math.log10(1 + abs(thr)), color="#a00", lw=0.8, ls="--")
    ax.set_xlabel("sign(ΔBIC) log10(1 + |ΔBIC|)  (green: detected; dashed: threshold)",
                  fontsize=8)
    ax.tick_params(labelsize=7)
    return _png(fig)


def _table(head: list[str], rows: list[list[str]], left: int = 1) -> str:
    th = "".join(f"<th class='{'l' if i < left else ''}'>{h}</th>" for i, h in enumerate(head))
    body = "".join("<tr>" + "".join(f"<td class='{'l' if i < left else ''}'>{v}</td>"
                                    for i, v in enumerate(r)) + "</tr>" for r in rows)
    return f"<table><tr>{th}</tr>{body}</table>"


def write_report(res: DiagnosisResult, path: str | Path) -> Path:
    """Write the HTML report of ``res`` to ``path``."""
    path = Path(path)
    speed = float(res.plots.get("speed", res.original_plant.line.nominal_speed))
    if res.effect == "none" and res.unexplained:
        verdict = ("No known effect is detected, but <span class='bad'>the residual is not "
                   "clean: none of the known effects explains this</span> (below).")
    elif res.effect == "none" and res.rejected:
        verdict = ("No missing effect named: " + _e(res.rejected[0].label_text())
                   + " was detected but is not named, because "
                   + _e("; ".join(res.rejected[0].rejected_because or [])) + ".")
    elif res.effect == "none":
        verdict = "No missing effect detected: the model explains the data within the noise."
    elif res.effect == "ambiguous":
        verdict = ("Ambiguous: the data favour several candidates about equally: "
                   + ", ".join(_e(t) for t in res.tied))
    else:
        verdict = f"Missing effect: <b>{_e(res.effect)}</b>" + (
            f" at unit {_e(res.unit)}" if res.unit is not None else " (press-wide)")
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>regctl diagnose: "
             f"{_e(res.source)}</title><style>{_CSS}</style></head><body>",
             "<h1>Model-discrepancy diagnosis</h1>",
             f"<p class='small'>data {_e(res.source)} &middot; plant "
             f"{_e(res.original_plant.name)} ({_e(res.original_plant.source)}) &middot; "
             f"{_e(len(res.candidates))} candidates &middot; bootstrap B = "
             f"{_e(res.config.bootstrap)} &middot; {res.timing.get('total', 0):.1f} s</p>",
             f"<p class='verdict'>{verdict}</p>"]
    if res.unexplained:
        rows = []
        for f in res.unexplained:
            sc, u = _scale(f["unit"])
            rows.append([_e(f["channel"]), _e(f["test"]),
                         _fmt(f["frequency_hz"], 4), _fmt(sc * f["amplitude"], 3), _e(u),
                         _fmt(f["statistic"], 4), _fmt(f["threshold"], 4),
                         _fmt(sc * f["resolution"], 3)])
        parts.append("<h2 class='bad'>Unexplained by every known effect</h2>"
                     + _table(["channel", "test", "frequency [Hz]", "amplitude / RMS", "unit",
                               "statistic", "family-wise threshold", "sensor resolution"],
                              rows, left=2)
                     + "<p class='small'>Significant at a family-wise 1 % over the record's "
                     "channels and at least what the sensors resolve (see "
                     "sensor_resolution in diagnosis.json): a finding about the press or the "
                     "model that the candidate library does not cover.</p>")
    if res.parameters:
        rows = [[_e(k), _fmt(p.value, 6), _fmt(p.std, 3), _e(p.unit), _e(p.note)]
                for k, p in res.parameters.items()]
        parts.append("<h2>Fitted parameters</h2>"
                     + _table(["parameter", "value", "std", "unit", "note"], rows))
    parts.append("<h2>Gap on the validation part</h2>")
    gb, ga = res.gap_before, res.gap_after
    rows = []
    for ch in gb["nrmse"]:
        s, u = _scale(gb["units"][ch])
        rb, ra = gb["residual_rms"][ch], ga["residual_rms"][ch]
        ratio = ra / rb if rb else None
        pb = gb.get("prediction_rms", {}).get(ch)
        pa = ga.get("prediction_rms", {}).get(ch)
        rows.append([_e(ch), _fmt(gb["fit_percent"][ch], 3), _fmt(ga["fit_percent"][ch], 3),
                     _fmt(None if rb is None else s * rb), _fmt(None if ra is None else s * ra),
                     _fmt(None if pb is None else s * pb), _fmt(None if pa is None else s * pa),
                     _e(u), _fmt(ratio, 3)])
    parts.append(_table(["channel", "fit % before", "fit % after", "simulation residual RMS "
                         "before", "after", "prediction residual RMS before", "after", "unit",
                         "simulation after/before"], rows))
    k_pred = gb.get("prediction_marks")
    crit = res.added[0].gap_criterion if res.added else None
    parts.append("<p class='small'>Simulation residual: the model run open loop on the "
                 "record's inputs (output error). Prediction residual: the register "
                 f"re-anchored at the measured mark every {_e(k_pred)} marks (state-corrected "
                 "prediction; the anchor's own noise makes white mark noise sqrt(2) times "
                 "larger); tensions are not re-anchored."
                 + (f" The gap criterion used: {_e(crit)} residual." if crit else "")
                 + "</p>")
    parts.append(f"<img alt='residuals' src='{_residual_figure(res)}'>")
    if res.diagnostics_before:
        parts.append(f"<h2>Spectra and lines</h2><img alt='spectra' "
                     f"src='{_spectrum_figure(res, speed)}'>")
        rows = []
        for ch, d in res.diagnostics_before.items():
            fams = "; ".join(f"{f['f0']:.4g} Hz x{f['harmonics']}"
                             + (f" ({', '.join(f['matches'])})" if f["matches"] else "")
                             for f in d["families"]) or "-"
            after = res.diagnostics_after.get(ch, {})
            fams_a = "; ".join(f"{f['f0']:.4g} Hz" for f in after.get("families", [])) or "-"
            fl, fa = d["flags"], after.get("flags", {})
            rows.append([_e(ch), _e(fams), _e(fams_a),
                         _flag(fl.get("ljung_box")) + " / " + _flag(fa.get("ljung_box")),
                         _flag(fl.get("xcorr_ratio")) + " / " + _flag(fa.get("xcorr_ratio")),
                         _flag(fl.get("coherence")) + " / " + _flag(fa.get("coherence"))])
        parts.append(_table(["channel", "line families before", "after",
                             "whiteness (LB) before/after", "input x-corr", "coherence"],
                            rows, left=3))
        parts.append("<p class='small'>Thresholds: 99 % quantiles on simulated no-effect "
                     "residuals (the channel's noise model, same inputs); 'flag' means the "
                     "statistic exceeds it.</p>")
    parts.append("<h2>Candidates</h2>")
    parts.append(f"<img alt='scores' src='{_score_figure(res)}'>")
    rows = [[_e(c.label), _fmt(c.delta_bic, 5), _fmt(c.threshold, 4),
             "<span class='ok'>yes</span>" if c.detected else "no", _fmt(c.p_bootstrap, 3),
             _e(c.n_params), _e("; ".join(c.notes))]
            for c in sorted(res.candidates, key=lambda c: c.delta_bic)]
    parts.append(_table(["candidate", "ΔBIC", "threshold", "detected", "p (bootstrap)",
                         "params", "notes"], rows))
    if res.steps:
        parts.append("<h2>Steps</h2><ol>")
        for s in res.steps:
            txt = _e(s.decision) + ": " + _e(s.effect) + (
                f" at unit {_e(s.unit)}" if s.unit is not None else "")
            if s.delta_bic is not None:
                txt += f", ΔBIC {s.delta_bic:.1f}"
            if s.runner_up:
                txt += f", runner-up {_e(s.runner_up[0])} ({s.runner_up[1]:.1f})"
            if s.validated is not None:
                txt += ", validated" if s.validated else ", <span class='bad'>not validated</span>"
            if s.lines_left and s.lines_left.get("max_F") is not None:
                ll = s.lines_left
                txt += (f"; line left at its frequencies: F = {ll['max_F']:.3g} vs "
                        f"{ll['threshold']:.3g} ({'yes' if ll['significant'] else 'no'})")
            parts.append(f"<li>{txt}</li>")
        parts.append("</ol>")
    if res.limitations or res.notes:
        parts.append("<h2>Limitations and notes</h2><ul>")
        parts += [f"<li>{_e(x)}</li>" for x in res.limitations + res.notes]
        parts.append("</ul>")
    parts.append("</body></html>")
    path.write_text("\n".join(parts), encoding="utf-8")
    return path


def _flag(v: bool | None) -> str:
    if v is None:
        return "-"
    return "<span class='bad'>flag</span>" if v else "<span class='ok'>ok</span>"

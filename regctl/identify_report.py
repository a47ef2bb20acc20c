"""DIR/index.html of an identification: estimates, identifiability, validation,
and measured against simulated signals before (prior) and after (identified).

Figures are PNG embedded as base64 (matplotlib's object API, Agg canvas);
every name from the data or the plant is HTML-escaped.
"""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path
from typing import TYPE_CHECKING, Any

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .diagnose.report import _CSS  # the diagnosis page's style: one house style
from .fileio import atomic_write_text

if TYPE_CHECKING:  # pragma: no cover
    from .identify import IdentificationResult



def _e(x: Any) -> str:
    return html.escape(str(x))


def _png(fig: Figure) -> str:
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80, bbox_inches="tight")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _signals_figure(res: IdentificationResult, i: int) -> str:
    rec = res.records[i]
    ch = rec.channels
    fig = Figure(figsize=(11, 2.4 * len(ch)))
    for c, name in enumerate(ch.names):
        ax = fig.add_subplot(len(ch), 1, c + 1)
        sc, unit = (1e6, "um") if ch.units[c] == "m" else (1.0, "N")
        t = ch.times[c]
        ax.plot(t, sc * ch.measured[c], ".", ms=2, color="0.5", label="measured")
        ax.plot(t, sc * res.runs_before[i].values[c], lw=0.8, color="tab:red",
                label="prior model")
        ax.plot(t, sc * res.runs_after[i].values[c], lw=0.8, color="tab:blue",
                label="identified model")
        ax.axvspan(rec.t_split, t[-1] if len(t) else rec.t_split, color="0.92", zorder=0)
        ax.set_ylabel(f"{name} [{unit}]")
        if c == 0:
            ax.legend(loc="upper right", fontsize=8, ncol=3)
    ax.set_xlabel("t [s] (shaded: held-out validation part)")
    return _png(fig)


def _residual_figure(res: IdentificationResult, i: int) -> str:
    rec = res.records[i]
    ch = rec.channels
    fig = Figure(figsize=(11, 2.0 * len(ch)))
    for c, name in enumerate(ch.names):
        ax = fig.add_subplot(len(ch), 1, c + 1)
        sc, unit = (1e6, "um") if ch.units[c] == "m" else (1.0, "N")
        t = ch.times[c]
        for run, col, lab in ((res.runs_before[i], "tab:red", "prior"),
                              (res.runs_after[i], "tab:blue", "identified")):
            ax.plot(t, sc * (ch.measured[c] - run.values[c]), lw=0.7, color=col,
                    label=f"measured - {lab} model")
        ax.axvspan(rec.t_split, t[-1] if len(t) else rec.t_split, color="0.92", zorder=0)
        ax.set_ylabel(f"{name} residual [{unit}]")
        if c == 0:
            ax.legend(loc="upper right", fontsize=8, ncol=2)
    ax.set_xlabel("t [s] (shaded: held-out validation part)")
    return _png(fig)


def _fmt(x: Any) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.4g}"
    return _e(x)


def write_report(res: IdentificationResult, path: str | Path) -> Path:
    """Write the self-contained HTML page."""
    doc = res.to_json()
    out = [f"<!doctype html><html><head><meta charset='utf-8'><title>regctl identify: "
           f"{_e(res.prior.name)}</title><style>{_CSS}</style></head><body>"]
    out.append(f"<h1>Identification of {_e(res.prior.name)}</h1>")
    out.append(f"<p class='small'>data: {_e(', '.join(res.sources))}; prior plant "
               f"{_e(res.prior.source)}; {res.model_evaluations} model evaluations in "
               f"{res.wall_time_s:.1f} s; derivatives: {_e(res.derivatives)}</p>")
    out.append("<h2>Estimates (95 % intervals from the Fisher information)</h2><table>"
               "<tr><th class=l>parameter</th><th>prior</th><th>estimate</th><th>95 % low"
               "</th><th>95 % high</th><th>unit</th><th class=l>status</th></tr>")
    for e in res.estimates:
        status = "identified" if e.identified else "<span class=bad>not identified</span>"
        if e.at_bound:
            status += " (at a bound)"
        out.append(f"<tr><td class=l>{_e(e.name)}</td><td>{e.prior:.5g}</td>"
                   f"<td>{e.value:.5g}</td><td>{e.low:.4g}</td><td>{e.high:.4g}</td>"
                   f"<td>{_e(e.unit)}</td><td class=l>{status}</td></tr>")
    for k, d in res.noise.items():
        out.append(f"<tr><td class=l>{_e(k)}</td><td>{_fmt(d['prior'])}</td>"
                   f"<td>{_fmt(d['value'])}</td><td>-</td><td>-</td><td>{_e(d['unit'])}</td>"
                   f"<td class=l>{_e(d['note'])}</td></tr>")
    out.append("</table>")
    ident = doc["identifiability"]
    out.append("<h2>Identifiability</h2>")
    out.append(f"<p>Singular values of the scaled Jacobian: "
               f"{_e(', '.join(f'{s:.3g}' for s in ident['singular_values']))}.</p>")
    if ident["unidentified"]:
        out.append("<p class=bad>The data cannot separate:</p><ul>")
        for u in ident["unidentified"]:
            hw = u["half_width_log95"]
            out.append(f"<li>{_e(u['combination'])} (95 % half-width "
                       f"{_fmt(hw)} in log units); separated by: "
                       f"{_e('; '.join(u['separated_by']))}</li>")
        out.append("</ul>")
    else:
        out.append("<p>Every direction of the parameter space is determined.</p>")
    for pr in ident["correlations"]:
        out.append(f"<p>correlation {_e(pr['pair'][0])} / {_e(pr['pair'][1])}: "
                   f"{pr['correlation']:+.3f}</p>")
    out.append("<h2>Validation on the held-out part</h2><table><tr><th class=l>channel</th>"
               "<th>fit % before</th><th>fit % after</th><th>RMS before</th><th>RMS after</th>"
               "<th>Ljung-Box p after</th></tr>")
    for name, row in res.validation.items():
        sc = 1e6 if row["unit"] == "m" else 1.0
        u = "um" if row["unit"] == "m" else "N"
        b, a = row["before"], row["after"]
        out.append(f"<tr><td class=l>{_e(name)}</td><td>{_fmt(b['fit_percent'])}</td>"
                   f"<td>{_fmt(a['fit_percent'])}</td><td>{sc * b['rms']:.4g} {u}</td>"
                   f"<td>{sc * a['rms']:.4g} {u}</td><td>{_fmt(a['ljung_box_p'])}</td></tr>")
    out.append("</table>")
    for i, src in enumerate(res.sources):
        out.append(f"<h2>Measured and simulated: {_e(src)}</h2>")
        out.append(f"<img alt='signals' src='{_signals_figure(res, i)}'>")
        out.append(f"<img alt='residuals' src='{_residual_figure(res, i)}'>")
    for n in res.notes:
        out.append(f"<p class=bad>{_e(n)}</p>")
    out.append("</body></html>\n")
    return atomic_write_text(path, "\n".join(out))

"""A sweep's outputs: ``runs.parquet``, ``summary.json`` and ``index.html``.

``runs.parquet`` holds one row per run x colour (SI units); ``summary.json``
per strategy and scenario: quantiles of the peak and RMS register error, the
probability that a run keeps every colour within the tolerance with its
Wilson 95 % interval (a diverged or failed run counts as outside), the worst
1 % of runs, and the parameters ranked by the Spearman rank correlation of
their drawn value with the run's peak error (its largest over colours).
The page shows them as plots (µm for display).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from .. import __version__
from ..fileio import atomic_write_many

SUMMARY_FORMAT = "regctl sweep summary 1"
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95, 0.99)
#: z of the two-sided 95 % normal interval.
Z95 = 1.959963984540054
UNITS = {"speed": "m/s", "peak_error": "m", "rms_error": "m", "travel": "m",
         "max_rate": "m/s", "violations": "count", "fallbacks": "count"}


def wilson(k: int, n: int, z: float = Z95) -> dict:
    """Wilson score interval of a binomial proportion ``k / n``."""
    if n == 0:
        return {"p": None, "low": None, "high": None, "k": 0, "n": 0, "method": "Wilson 95 %"}
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return {"p": p, "low": max(0.0, c - h), "high": min(1.0, c + h), "k": k, "n": n,
            "method": "Wilson 95 %"}


def parquet_bytes(rows: list[dict]) -> bytes:
    """The rows as a Parquet file (one row group per 100k rows)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    sink = pa.BufferOutputStream()
    pq.write_table(pa.Table.from_pylist(rows), sink)
    return sink.getvalue().to_pybytes()


def _runs(rows: list[dict]) -> dict[tuple, list[dict]]:
    """Rows grouped by run (task and sample)."""
    out: dict[tuple, list[dict]] = {}
    for r in rows:
        out.setdefault((r["sample"], r["task"]), []).append(r)
    return out


def _quantiles(x: np.ndarray) -> dict:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {}
    return {f"q{round(100 * q):02d}": float(np.quantile(x, q)) for q in QUANTILES} | {
        "max": float(x.max()), "mean": float(x.mean())}


def group_summary(rows: list[dict], params: list[str], tolerance: float) -> dict:
    """The figures of one strategy and scenario (see the module docstring)."""
    from scipy.stats import spearmanr

    peak = np.array([r["peak_error"] for r in rows], dtype=float)
    rms = np.array([r["rms_error"] for r in rows], dtype=float)
    runs = _runs(rows)
    run_peak, inside, run_params, ids = [], [], [], []
    for (sample, _), rs in runs.items():
        ok = all(r["status"] == "ok" for r in rs)
        pk = max(r["peak_error"] for r in rs) if ok else math.inf
        run_peak.append(pk)
        inside.append(ok and pk <= tolerance)
        run_params.append([rs[0][p] for p in params])
        ids.append({"sample": sample, "speed": rs[0]["speed"], "seed": rs[0]["seed"],
                    "peak_error": pk if math.isfinite(pk) else None,
                    "status": next((r["status"] for r in rs if r["status"] != "ok"), "ok")})
    run_peak = np.array(run_peak)
    colours = sorted({r["unit"] for r in rows})
    per_colour = {}
    for k in colours:
        rk = [r for r in rows if r["unit"] == k]
        n_in = sum(r["status"] == "ok" and r["peak_error"] <= tolerance for r in rk)
        per_colour[str(k)] = wilson(n_in, len(rk))
    n_worst = max(1, math.ceil(0.01 * len(run_peak)))
    order = np.argsort(-run_peak, kind="stable")[:n_worst]
    worst = [ids[i] for i in order]
    finite_worst = [run_peak[i] for i in order if math.isfinite(run_peak[i])]
    sens = []
    P = np.array(run_params, dtype=float).reshape(len(run_peak), len(params))
    for j, p in enumerate(params):
        col = P[:, j]
        if len(col) < 3 or np.ptp(col) == 0 or np.ptp(run_peak[np.isfinite(run_peak)]
                                                      if np.isfinite(run_peak).any()
                                                      else [0]) == 0:
            rho, pval = float("nan"), float("nan")
        else:
            res = spearmanr(col, run_peak)
            rho, pval = float(res.statistic), float(res.pvalue)
        sens.append({"parameter": p, "spearman_rho": None if math.isnan(rho) else rho,
                     "p_value": None if math.isnan(pval) else pval})
    sens.sort(key=lambda s: -abs(s["spearman_rho"]) if s["spearman_rho"] is not None else 1.0)
    return {
        "runs": len(runs), "rows": len(rows),
        "diverged_runs": sum(any(r["diverged"] for r in rs) for rs in runs.values()),
        "failed_runs": sum(any(r["status"].startswith("failed") for r in rs)
                           for rs in runs.values()),
        "peak_error_m": _quantiles(peak), "rms_error_m": _quantiles(rms),
        "within_tolerance": wilson(int(sum(inside)), len(inside)),
        "within_tolerance_per_colour": per_colour,
        "worst_1_percent": {"runs": len(worst), "threshold_peak_error_m":
                            float(min(finite_worst)) if finite_worst else None,
                            "mean_peak_error_m": float(np.mean(finite_worst))
                            if finite_worst else None, "worst": worst},
        "sensitivity": sens,
    }


def summarise(rows: list[dict], params: list[str], tolerance: float) -> dict:
    """``{strategy: {scenario: group_summary}}``."""
    out: dict[str, dict] = {}
    strategies = list(dict.fromkeys(r["strategy"] for r in rows))
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    for s in strategies:
        out[s] = {}
        for sc in scenarios:
            g = [r for r in rows if r["strategy"] == s and r["scenario"] == sc]
            if g:
                out[s][sc] = group_summary(g, params, tolerance)
    return out


def _clean(o):
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, list):
        return [_clean(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return None if math.isnan(o) else ("inf" if o > 0 else "-inf")
    if isinstance(o, np.generic):
        return _clean(o.item())
    return o


def plots(rows: list[dict], summary: dict, tolerance: float, folder: Path) -> dict[str, object]:
    """The page's figures as PNG writers (distributions, tolerance probability,
    sensitivity)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    strategies = list(summary)
    scenarios = list(dict.fromkeys(sc for s in summary.values() for sc in s))
    figs = {}

    fig, axes = plt.subplots(1, len(scenarios), figsize=(5 * len(scenarios), 4), squeeze=False)
    for ax, sc in zip(axes[0], scenarios, strict=True):
        data = [[1e6 * r["peak_error"] for r in rows if r["strategy"] == s
                 and r["scenario"] == sc and math.isfinite(r["peak_error"])] for s in strategies]
        ax.boxplot([d if d else [np.nan] for d in data], whis=(1, 99), showfliers=True)
        ax.set_xticks(range(1, len(strategies) + 1), strategies, rotation=30)
        ax.axhline(1e6 * tolerance, color="r", ls="--", lw=1, label="tolerance")
        ax.set_title(f"{sc}: peak register error per colour")
        ax.set_ylabel("peak |e| [µm]")
        ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    figs["distributions.png"] = fig

    fig, axes = plt.subplots(1, len(scenarios), figsize=(5 * len(scenarios), 4), squeeze=False)
    for ax, sc in zip(axes[0], scenarios, strict=True):
        p, lo, hi = [], [], []
        for s in strategies:
            w = summary[s].get(sc, {}).get("within_tolerance", {})
            p.append(w.get("p") or 0.0)
            lo.append((w.get("p") or 0.0) - (w.get("low") or 0.0))
            hi.append((w.get("high") or 0.0) - (w.get("p") or 0.0))
        ax.bar(range(len(strategies)), p, yerr=[lo, hi], capsize=4)
        ax.set_xticks(range(len(strategies)), strategies, rotation=30)
        ax.set_ylim(0, 1.05)
        ax.set_title(f"{sc}: P(all colours within ±{1e6 * tolerance:g} µm)")
        ax.set_ylabel("probability (Wilson 95 % interval)")
    fig.tight_layout()
    figs["tolerance.png"] = fig

    params = [e["parameter"] for e in next(iter(next(iter(summary.values())).values()))
              ["sensitivity"]] if summary else []
    if params:
        fig, axes = plt.subplots(1, len(scenarios), figsize=(5 * len(scenarios),
                                                             1.2 + 0.35 * len(params)
                                                             * len(strategies) ** 0.5),
                                 squeeze=False)
        for ax, sc in zip(axes[0], scenarios, strict=True):
            width = 0.8 / max(len(strategies), 1)
            for i, s in enumerate(strategies):
                sens = {e["parameter"]: e["spearman_rho"]
                        for e in summary[s].get(sc, {}).get("sensitivity", [])}
                y = np.arange(len(params)) + i * width
                ax.barh(y, [sens.get(p) or 0.0 for p in params], height=width, label=s)
            ax.set_yticks(np.arange(len(params)) + 0.4 - width / 2, params, fontsize=8)
            ax.axvline(0, color="k", lw=0.5)
            ax.set_xlim(-1, 1)
            ax.set_title(f"{sc}: Spearman rho with the run's peak")
            ax.legend(fontsize=7)
        fig.tight_layout()
        figs["sensitivity.png"] = fig

    writers = {}
    for name, f in figs.items():
        buf = io.BytesIO()
        f.savefig(buf, format="png", dpi=90)
        plt.close(f)
        writers[name] = buf.getvalue()
    return writers


def _page(summary: dict, meta: dict, images: list[str]) -> str:
    import html

    tol = meta["tolerance_m"]
    lines = ["<!doctype html><html><head><meta charset='utf-8'>",
             f"<title>regctl sweep {html.escape(meta['name'])}</title>",
             "<style>body{font-family:sans-serif;max-width:70em;margin:2em auto}"
             "td,th{padding:2px 8px;text-align:right}</style></head><body>",
             f"<h1>Sweep {html.escape(meta['name'])} on {html.escape(meta['plant'])}</h1>",
             f"<p>{meta['samples']} plant samples ({html.escape(meta['sampler'])}, seed "
             f"{meta['sampler_seed']}), {meta['tasks']} closed-loop runs; tolerance "
             f"±{1e6 * tol:g} µm. Generated by regctl {__version__}. "
             "Data: <a href='runs.parquet'>runs.parquet</a>, "
             "<a href='summary.json'>summary.json</a>.</p>",
             "<table><tr><th>strategy</th><th>scenario</th><th>runs</th><th>median peak "
             "[µm]</th><th>p95 peak [µm]</th><th>P(within)</th><th>95 % interval</th>"
             "<th>diverged</th><th>failed</th><th>top parameter (rho)</th></tr>"]
    for s, byc in summary.items():
        for sc, g in byc.items():
            w = g["within_tolerance"]
            top = g["sensitivity"][0] if g["sensitivity"] else None
            top_txt = (f"{html.escape(top['parameter'])} ({top['spearman_rho']:+.2f})"
                       if top and top["spearman_rho"] is not None else "-")
            pk = g["peak_error_m"]
            lines.append(
                f"<tr><td>{html.escape(s)}</td><td>{html.escape(sc)}</td><td>{g['runs']}</td>"
                f"<td>{1e6 * pk['q50']:.2f}</td><td>{1e6 * pk['q95']:.2f}</td>"
                if pk else f"<tr><td>{html.escape(s)}</td><td>{html.escape(sc)}</td>"
                f"<td>{g['runs']}</td><td>-</td><td>-</td>")
            lines.append(f"<td>{w['p']:.3f}</td><td>[{w['low']:.3f}, {w['high']:.3f}]</td>"
                         f"<td>{g['diverged_runs']}</td><td>{g['failed_runs']}</td>"
                         f"<td>{top_txt}</td></tr>")
    lines.append("</table>")
    for img in images:
        lines.append(f"<p><img src='{img}' alt='{img}' style='max-width:100%'></p>")
    lines.append("</body></html>")
    return "\n".join(lines) + "\n"


def write_outputs(rows: list[dict], params: list[str], out: Path, meta: dict) -> dict:
    """runs.parquet, summary.json, index.html and the PNGs; the summary."""
    summary = _clean(summarise(rows, params, meta["tolerance_m"]))
    images = plots(rows, summary, meta["tolerance_m"], out)
    page = _page(summary, meta, list(images))
    doc = {"format": SUMMARY_FORMAT, "regctl_version": __version__, **_clean(meta),
           "units": UNITS, "parameters": params, "summary": summary}

    writers = {out / "runs.parquet": _binary(parquet_bytes(rows)),
               out / "index.html": lambda f: f.write(page)}
    for name, data in images.items():
        writers[out / name] = _binary(data)
    atomic_write_many(writers, manifest=out / "summary.json", meta=doc, indent=1)
    return doc


def _binary(data: bytes):
    """A writer of :func:`atomic_write_many` (text mode) for bytes."""
    def write(f):
        f.flush()
        f.buffer.write(data)
        f.buffer.flush()
    return write


def read_summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())

"""The report's figures (matplotlib, Agg canvas, object-oriented API).

This is the only module of regctl that imports matplotlib.  No pyplot: every
figure is a :class:`matplotlib.figure.Figure` on its own Agg canvas, so
drawing needs no display and keeps no global state between figures.
Quantities arrive in SI and are drawn in the page's display units:
registration error in µm, compensator position in mm, speed in m/min,
frequency in Hz.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.backends.backend_pdf import PdfPages
from matplotlib.figure import Figure
from matplotlib.patches import Circle

DPI = 90


def _figure(width: float, height: float, *, hspace: float = 0.45, wspace: float = 0.28
            ) -> Figure:
    """A figure with fixed margins in inches (cheaper than a layout engine,
    which would double the drawing time of the report's figures)."""
    fig = Figure(figsize=(width, height), dpi=DPI)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=0.75 / width, right=1 - 0.75 / width, top=1 - 0.75 / height,
                        bottom=0.6 / height, hspace=hspace, wspace=wspace)
    return fig


def _colours(n: int) -> list:
    import matplotlib

    cmap = matplotlib.colormaps["tab10" if n <= 10 else "viridis"]
    return [cmap(i if n <= 10 else i / max(n - 1, 1)) for i in range(n)]


def _save(fig: Figure, path: Path) -> Figure:
    fig.savefig(path, dpi=DPI)
    return fig


def loop_figure(path: Path, w: np.ndarray, loops: dict[int, np.ndarray], dt: float, *,
                title: str, ms_max: float | None = None) -> Figure:
    """Bode magnitude and phase, Nyquist, and |S|, |T| of every colour's loop.

    Parameters
    ----------
    path : Path
        PNG to write.
    w : numpy.ndarray
        Frequencies [rad/s].
    loops : dict[int, numpy.ndarray]
        Colour k -> loop-at-a-time transfer L_k on ``w``.
    dt : float
        Sample period [s] (the Nyquist frequency is marked).
    title : str
        Figure title.
    ms_max : float, optional
        Ms target: drawn as a line on |S| and as the circle |1 + L| = 1/Ms.
    """
    fig = _figure(11.0, 7.5, hspace=0.35)
    (a_mag, a_nyq), (a_ph, a_st) = fig.subplots(2, 2)
    f = w / (2 * math.pi)
    sel = f >= 1e-3 * 0.5 / dt  # Bode plots: the three decades below Nyquist
    cols = _colours(len(loops))
    for c, (k, L) in zip(cols, sorted(loops.items()), strict=True):
        S = 1.0 / (1.0 + L)
        phase = np.degrees(np.unwrap(np.angle(L)))
        a_mag.semilogx(f[sel], 20 * np.log10(np.abs(L[sel])), color=c, lw=1.2,
                       label=f"colour {k}")
        a_ph.semilogx(f[sel], phase[sel], color=c, lw=1.2)
        a_nyq.plot(L.real, L.imag, color=c, lw=1.2)
        a_st.semilogx(f[sel], 20 * np.log10(np.abs(S[sel])), color=c, lw=1.2)
        a_st.semilogx(f[sel], 20 * np.log10(np.abs((L * S)[sel])), color=c, lw=1.0, ls="--")
    a_mag.axhline(0.0, color="0.4", lw=0.8)
    a_mag.set(ylabel="|L| [dB]", title="Bode magnitude")
    a_ph.set(xlabel="frequency [Hz]", ylabel="arg L [deg]", title="Bode phase")
    for ph in (-180.0, -540.0):
        a_ph.axhline(ph, color="0.4", lw=0.8, ls=":")
    th = np.linspace(0, 2 * math.pi, 200)
    a_nyq.plot(np.cos(th), np.sin(th), color="0.6", lw=0.8)
    a_nyq.plot([-1], [0], "k+", ms=12, mew=2)
    if ms_max:
        a_nyq.add_patch(Circle((-1, 0), 1 / ms_max, fill=False, ec="red", ls="--", lw=1.0))
        a_st.axhline(20 * math.log10(ms_max), color="red", ls="--", lw=1.0,
                     label=f"Ms target {ms_max:g}")
        a_st.legend(loc="lower right", fontsize=8)
    a_nyq.set(xlim=(-3, 2), ylim=(-2.5, 2.5), aspect="equal", xlabel="Re L", ylabel="Im L",
              title="Nyquist (red: |1 + L| = 1/Ms target)")
    a_st.set(xlabel="frequency [Hz]", ylabel="[dB]",
             title="sensitivity |S| (solid), complementary |T| (dashed)")
    for a in (a_mag, a_ph, a_st):
        a.axvline(0.5 / dt, color="0.6", lw=0.8, ls=":")
        a.grid(True, which="both", alpha=0.3)
    a_nyq.grid(True, alpha=0.3)
    a_mag.legend(fontsize=8, ncol=2)
    fig.suptitle(title)
    return _save(fig, path)


def linear_figure(path: Path, responses: Sequence[dict], *, title: str) -> Figure:
    """Closed-loop (solid) against open-loop (dashed grey) linear responses,
    one panel per speed.

    ``responses`` items: ``speed`` [m/s], ``onset`` [s], ``t`` [s], ``closed``
    and ``open`` registration errors [m], shape (N - 1, len(t)).
    """
    n = len(responses)
    ncol = 2 if n > 1 else 1
    nrow = math.ceil(n / ncol)
    fig = _figure(11.0, 3.2 * nrow + 0.6)
    axes = np.atleast_1d(fig.subplots(nrow, ncol, squeeze=False)).ravel()
    for a, r in zip(axes, responses, strict=False):
        cols = _colours(r["closed"].shape[0])
        for i, c in enumerate(cols):
            a.plot(r["t"], 1e6 * r["open"][i], color="0.6", lw=0.9, ls="--")
            a.plot(r["t"], 1e6 * r["closed"][i], color=c, lw=1.4, label=f"colour {i + 2}")
        a.axhline(0.0, color="0.4", lw=0.6)
        a.axvline(r["onset"], color="0.4", lw=0.6, ls=":")
        a.set(title=f"{60 * r['speed']:.0f} m/min", xlabel="time [s]",
              ylabel="registration error [µm]")
        a.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8, ncol=2)
    for a in axes[n:]:
        a.set_visible(False)
    fig.suptitle(title + " (dashed grey: compensators held)")
    return _save(fig, path)


def runs_figure(path: Path, runs: Sequence[dict], n_units: int, *, title: str,
                actuator: str = "compensator") -> Figure:
    """Registration error and compensator position over time, a row per run.

    With ``actuator = "phase"`` (an electronic line shaft's phase actuator)
    the position is cylinder k's phase offset on the master as surface
    length, and the panels say so.

    ``runs`` items carry ``scenario``, ``speed`` [m/s] (NaN for a ramp),
    ``status`` and ``trace`` (``t`` [s], ``error`` [m] and ``position`` [m],
    shape (N - 1, len(t)), ``v`` [m/s]).
    """
    n = max(len(runs), 1)
    moving = any(r.get("trace") is not None and np.any(r["trace"]["position"] != 0)
                 for r in runs)
    fig = _figure(11.0 if moving else 7.0, 2.3 * n + 0.9, hspace=0.55)
    axes = fig.subplots(n, 2 if moving else 1, squeeze=False)
    if not moving:  # compensators held: only the error is worth a panel
        axes = np.column_stack([axes[:, 0], [None] * n])
    cols = _colours(n_units - 1)
    for (a_e, a_u), run in zip(axes, runs, strict=False):
        label = run["scenario"] + ("" if not np.isfinite(run["speed"])
                                   else f" at {60 * run['speed']:.0f} m/min")
        tr = run.get("trace")
        if tr is None:
            a_e.text(0.5, 0.5, f"{label}: {run['status']}", ha="center", va="center",
                     transform=a_e.transAxes, wrap=True)
            if a_u is not None:
                a_u.set_visible(False)
            continue
        for i, c in enumerate(cols):
            a_e.plot(tr["t"], 1e6 * tr["error"][i], color=c, lw=1.0, label=f"colour {i + 2}")
            if a_u is not None:
                a_u.plot(tr["t"], 1e3 * tr["position"][i], color=c, lw=1.0)
        a_e.set(ylabel="error [µm]", title=label)
        if a_u is not None:
            if actuator == "phase":
                a_u.set(ylabel="phase offset [mm]", title=f"{label}: cylinder phase offset")
            else:
                a_u.set(ylabel="compensator [mm]", title=f"{label}: compensator position")
        if not np.isfinite(run["speed"]):
            a_v = (a_u if a_u is not None else a_e).twinx()
            a_v.plot(tr["t"], 60 * tr["v"], color="0.5", lw=0.8, ls=":")
            a_v.set_ylabel("speed [m/min]", color="0.4")
        for a in (a_e, a_u):
            if a is not None:
                a.grid(True, alpha=0.3)
    for a in axes[-1]:
        if a is not None:
            a.set_xlabel("time [s]")
    axes[0, 0].legend(fontsize=7, ncol=4)
    fig.suptitle(title)
    return _save(fig, path)


def comparison_figure(path: Path, table: dict) -> Figure:
    """Grouped bars: mean RMS and worst peak registration error per run.

    ``table``: ``runs`` (labels), ``strategies`` (names), ``rms`` and ``peak``
    [m], shape (strategies, runs).
    """
    runs, names = table["runs"], table["strategies"]
    rms, peak = np.asarray(table["rms"], float), np.asarray(table["peak"], float)
    fig = _figure(11.0, 7.0, hspace=0.35)
    a_r, a_p = fig.subplots(2, 1)
    x = np.arange(len(runs))
    width = 0.8 / max(len(names), 1)
    cols = _colours(len(names))
    for j, (name, c) in enumerate(zip(names, cols, strict=True)):
        off = (j - (len(names) - 1) / 2) * width
        a_r.bar(x + off, 1e6 * rms[j], width, color=c, label=name)
        a_p.bar(x + off, 1e6 * peak[j], width, color=c)
    ticks = [r.replace(" ", "\n", 1) for r in runs]  # "tension-step\n60 m/min"
    for a, lab in ((a_r, "mean RMS error over colours [µm]"),
                   (a_p, "largest peak error over colours [µm]")):
        a.set_xticks(x, ticks, fontsize=8)
        a.set_ylabel(lab)
        a.grid(True, axis="y", alpha=0.3)
    a_r.legend(fontsize=8, ncol=min(len(names), 5))
    fig.suptitle("Nonlinear closed-loop runs: all strategies")
    return _save(fig, path)


def text_page(lines: Sequence[str], title: str) -> Figure:
    """A page of monospaced text (the PDF's summary page)."""
    fig = Figure(figsize=(8.27, 11.69), dpi=DPI)
    FigureCanvasAgg(fig)
    fig.text(0.06, 0.96, title, fontsize=14, weight="bold", va="top")
    fig.text(0.06, 0.92, "\n".join(lines), family="monospace", fontsize=7.5, va="top")
    return fig


def write_pdf(path: Path, pages: Sequence[Figure]) -> None:
    """All ``pages`` in one PDF file."""
    with PdfPages(path) as pdf:
        for fig in pages:
            pdf.savefig(fig)


def interaction_figure(path: Path | None, result: dict) -> Figure:
    """The interaction between units (:mod:`regctl.interaction`): per speed,
    |λ_kk| and the largest off-diagonal |λ| over frequency, and the
    downstream-propagation matrix of the compensator steps (peak |e_m| over
    the peak of the unit's own colour) as a heat map.

    Parameters
    ----------
    path : Path or None
        PNG to write (None: only return the figure).
    result : dict
        :meth:`regctl.interaction.InteractionResult.to_dict`.
    """
    speeds = result["speeds"]
    n = len(speeds)
    fig = _figure(4.6 * n, 7.6, hspace=0.5, wspace=0.35)
    for c, s in enumerate(speeds):
        rga = s["rga"]
        f = np.asarray(rga["frequency_hz"])
        ax = fig.add_subplot(2, n, c + 1)
        diag = np.asarray(rga["diagonal_abs"], float).reshape(len(rga["units"]), -1)
        cols = _colours(len(rga["units"]))
        for k, row, col in zip(rga["units"], diag, cols, strict=True):
            ax.loglog(f, row, color=col, lw=1, label=f"|λ{k}{k}|")
        if len(rga["units"]) > 1:
            ax.loglog(f, rga["offdiagonal_max_abs"], color="k", lw=1.6, ls="--",
                      label="max off-diag |λ|")
        ax.axhline(1.0, color="0.6", lw=0.6)
        ax.set_ylim(1e-3, 20)
        ax.set_xlabel("frequency [Hz]")
        ax.set_ylabel("|λ|")
        ax.set_title(f"RGA at {60 * s['speed']:.0f} m/min")
        ax.legend(fontsize=6, ncol=2, loc="lower left")
        ax = fig.add_subplot(2, n, n + c + 1)
        ratio = np.abs(np.asarray(s["downstream"]["ratio"], float))
        step = s["steps"]["compensator"]
        im = ax.imshow(100 * ratio.T, cmap="viridis", vmin=0, vmax=100, origin="upper")
        ax.set_xticks(range(len(step["units"])), [str(k) for k in step["units"]])
        ax.set_yticks(range(len(step["colours"])), [str(k) for k in step["colours"]])
        ax.set_xlabel("step of compensator k")
        ax.set_ylabel("colour m")
        ax.set_title("peak |e_m| / peak |e_k| [%]")
        for i in range(ratio.shape[0]):
            for m in range(ratio.shape[1]):
                v = 100 * ratio[i, m]
                ax.text(i, m, f"{v:.0f}" if v >= 1 else f"{v:.1f}", ha="center", va="center",
                        fontsize=6, color="w" if v < 60 else "k")
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    fig.suptitle(f"{result['plant']}: interaction between units", fontsize=10)
    if path is not None:
        _save(fig, Path(path))
    return fig

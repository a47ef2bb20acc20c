"""Measured press data: read, validate and condition a CSV for the model.

The file follows the ``regctl simulate`` schema (SI units): ``t`` [s], ``v``
[m/s] web speed at cylinder 1, ``T_0..T_N`` [N] load-cell tensions of spans
0..N, ``e_2..e_N`` [m] register marks (empty cells between marks) and
``dl_2..dl_N`` [m] compensator positions are required; ``u_2..u_N`` [m]
compensator commands are used when present; any other column is ignored.

Every problem is a :class:`~regctl.errors.DataFileError` that names the file,
the column, what was expected and what was found.  Short gaps in time and
short runs of empty cells in continuous columns are repaired by linear
interpolation and *reported* in :attr:`MeasuredData.notes`; long ones are
errors, because the model cannot be driven through them.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DataFileError
from ..plant import Plant

#: Longest run of missing samples (or gap in time) that is interpolated [s].
MAX_GAP_S = 2.0

#: Shortest record the workflow accepts [s] (burn-in plus two parts).
MIN_DURATION_S = 60.0

#: Relative speed deviation below which a record counts as steady running.
STEADY_SPEED = 2e-3

#: Largest plausible |registration error| [m]: a mark error beyond a few mm
#: means the presses are not in register at all, or the column is not metres.
MAX_REGISTRATION_M = 5e-3


@dataclass(frozen=True)
class MeasuredData:
    """A validated measured record on a uniform time grid.

    Attributes
    ----------
    source : str
        File name (or ``"<memory>"``), used in every message.
    t : numpy.ndarray
        Uniform time grid [s] starting at 0 (the file's first time is ``t0``).
    t0 : float
        Time of the first row in the file [s].
    dt : float
        Sample period [s].
    n_units : int
        Number of print units N.
    speed : numpy.ndarray
        Web speed at cylinder 1 [m/s] on ``t``.
    tensions : numpy.ndarray
        Load-cell tensions of spans 0..N [N], shape (N + 1, len(t)).
    compensators : numpy.ndarray
        Compensator positions dl_2..dl_N [m], shape (N - 1, len(t)).
    commands : numpy.ndarray or None
        Compensator commands u_2..u_N [m] if the file has them.
    marks : dict[int, tuple[numpy.ndarray, numpy.ndarray]]
        Register marks of colour k: (times [s] on the ``t`` axis, errors [m]).
    notes : tuple of str
        What was repaired or is worth knowing (gaps, empty cells, dropouts).
    """

    source: str
    t: np.ndarray
    t0: float
    dt: float
    n_units: int
    speed: np.ndarray
    tensions: np.ndarray
    compensators: np.ndarray
    commands: np.ndarray | None
    marks: dict[int, tuple[np.ndarray, np.ndarray]]
    notes: tuple[str, ...] = field(default=())

    @property
    def duration(self) -> float:
        """Length of the record [s]."""
        return float(self.t[-1])


def required_columns(n_units: int) -> list[str]:
    """Columns a measured CSV must have for an ``n_units`` press."""
    cols = ["t", "v"] + [f"T_{j}" for j in range(n_units + 1)]
    cols += [f"e_{k}" for k in range(2, n_units + 1)]
    cols += [f"dl_{k}" for k in range(2, n_units + 1)]
    return cols


def read_measured(path: str | Path, plant: Plant, *, max_gap: float = MAX_GAP_S
                  ) -> MeasuredData:
    """Read and validate a measured-data CSV for ``plant``.

    Parameters
    ----------
    path : str or Path
        CSV in the ``regctl simulate`` schema.
    plant : Plant
        The press the data come from (number of units, plausible ranges).
    max_gap : float
        Longest gap [s] that is interpolated rather than refused.

    Returns
    -------
    MeasuredData

    Raises
    ------
    DataFileError
        Missing or non-numeric column, time not increasing, implausible
        values for the column's unit, gaps too long, record too short.
    """
    p = Path(path)
    src = str(p)
    if not p.is_file():
        raise DataFileError(f"{src}: no such measured-data file")
    try:
        # utf-8-sig: a byte-order mark (spreadsheet exports) is not part of the header
        with p.open(newline="", encoding="utf-8-sig") as f:
            reader = csv.reader(f)
            try:
                header = [h.strip() for h in next(reader)]
            except StopIteration:
                raise DataFileError(f"{src}: empty file: expected a CSV header with "
                                    f"{', '.join(required_columns(plant.n_units)[:4])}, ..."
                                    ) from None
            rows = list(reader)
    except UnicodeDecodeError as err:
        raise DataFileError(f"{src}: not UTF-8 text ({err}); expected a CSV file") from err
    except csv.Error as err:
        nul = _first_nul(p)
        if nul is not None:
            raise DataFileError(
                f"{src}: line {reader.line_num}: NUL bytes (the first at byte {nul}): "
                "expected a text CSV; a logger that lost power or a pre-allocated file pads "
                "with NULs: cut the file before them") from None
        raise DataFileError(f"{src}: line {reader.line_num}: not a readable CSV ({err}); "
                            "expected comma-separated text") from None
    except MemoryError:
        raise DataFileError(f"{src}: {p.stat().st_size / 1e9:.3g} GB does not fit in memory: "
                            "expected a record small enough to load; split it") from None
    wanted = [c for c in header if _wanted(c, plant.n_units)]
    index = {c: i for i, c in enumerate(header)}
    columns: dict[str, np.ndarray] = {}
    for name in wanted:
        i = index[name]
        raw = np.array([r[i].strip() if i < len(r) else "" for r in rows], dtype=object)
        columns[name] = _to_float(raw, name, src)
    return measured_from_columns(columns, plant, source=src, max_gap=max_gap)


def _first_nul(p: Path, chunk: int = 1 << 20) -> int | None:
    """Byte offset of the first NUL byte in ``p`` (read in chunks), or None."""
    with p.open("rb") as f:
        pos = 0
        while block := f.read(chunk):
            i = block.find(b"\0")
            if i >= 0:
                return pos + i
            pos += len(block)
    return None


def _wanted(name: str, n: int) -> bool:
    if name in ("t", "v"):
        return True
    stem, _, num = name.partition("_")
    if not num.isdigit():
        return False
    k = int(num)
    if stem == "T":
        return 0 <= k <= n
    if stem in ("e", "dl", "u"):
        return 2 <= k <= n
    return False


def _to_float(raw: np.ndarray, name: str, src: str) -> np.ndarray:
    text = np.where(raw == "", "nan", raw).astype(str)
    try:
        return text.astype(float)
    except ValueError:
        for row, cell in enumerate(text):
            try:
                float(cell)
            except ValueError:
                raise DataFileError(
                    f"{src}: column '{name}', data row {row + 1}: expected a number in SI "
                    f"units (or an empty cell), found {cell!r}") from None
        raise  # pragma: no cover - unreachable


def measured_from_columns(columns: Mapping[str, np.ndarray], plant: Plant, *,
                          source: str = "<memory>", max_gap: float = MAX_GAP_S
                          ) -> MeasuredData:
    """Validate measured columns (name -> values, file schema) for ``plant``.

    Same checks and repairs as :func:`read_measured`, for data already in
    memory (e.g. from :mod:`regctl.synthetic`).
    """
    n = plant.n_units
    src = source
    missing = [c for c in required_columns(n) if c not in columns]
    if missing:
        raise DataFileError(
            f"{src}: missing column '{missing[0]}'"
            + (f" (and {len(missing) - 1} more: {', '.join(missing[1:6])})"
               if len(missing) > 1 else "")
            + f": a measured record of the {n}-unit press {plant.name} needs "
            f"{', '.join(required_columns(n))} (SI units; u_k optional)")
    t_raw = np.asarray(columns["t"], dtype=float)
    if len(t_raw) < 3:
        raise DataFileError(f"{src}: column 't': expected at least 3 data rows, "
                            f"found {len(t_raw)}")
    bad = np.flatnonzero(~np.isfinite(t_raw))
    if len(bad):
        raise DataFileError(f"{src}: column 't', data row {bad[0] + 1}: expected a time "
                            "in seconds in every row, found an empty or non-finite cell")
    step = np.diff(t_raw)
    nonpos = np.flatnonzero(step <= 0)
    if len(nonpos):
        i = nonpos[0]
        raise DataFileError(
            f"{src}: column 't' is not increasing: data row {i + 2} has t = "
            f"{t_raw[i + 1]:.9g} s after t = {t_raw[i]:.9g} s in row {i + 1}; expected "
            "strictly increasing times (sort the file, or split it where the clock reset)")
    has_mark = np.zeros(len(t_raw), dtype=bool)
    for k in range(2, n + 1):
        has_mark |= np.isfinite(np.asarray(columns[f"e_{k}"], dtype=float))
    dt, event = _sample_grid(t_raw, has_mark)
    # the rows at register-mark instants between the sample rows (as
    # 'regctl simulate' writes them) carry their marks and exact values of the
    # continuous signals; the regularity checks are the sample rows'
    step = np.diff(t_raw[~event])
    notes: list[str] = []
    long_gaps = np.flatnonzero(step > max(max_gap, 1.5 * dt))
    if len(long_gaps):
        rows = np.flatnonzero(~event)  # data rows of the sample grid
        i = long_gaps[0]
        raise DataFileError(
            f"{src}: column 't': a gap of {step[i]:.3g} s between rows {rows[i] + 1} and "
            f"{rows[i + 1] + 1} (t = {t_raw[rows[i]]:.6g} s): expected gaps of at most "
            f"{max_gap:g} s; split the record there and diagnose the parts separately")
    t0 = float(t_raw[0])
    n_rows = int(round((t_raw[-1] - t0) / dt)) + 1
    t = np.arange(n_rows) * dt
    tr = t_raw - t0
    irregular = np.abs(step - dt) > 0.01 * dt
    if irregular.any():
        gaps = step[step > 1.5 * dt]
        notes.append(
            f"time axis not uniform ({int(irregular.sum())} irregular steps"
            + (f", {len(gaps)} gaps up to {gaps.max():.3g} s" if len(gaps) else "")
            + f"): resampled to a uniform {dt:g} s grid by linear interpolation")
    if t[-1] < MIN_DURATION_S:
        raise DataFileError(
            f"{src}: column 't' spans {t[-1]:.4g} s: expected a record of at least "
            f"{MIN_DURATION_S:g} s (model start-up transient plus estimation and "
            "validation parts)")

    def continuous(name: str) -> np.ndarray:
        y = np.asarray(columns[name], dtype=float)
        y = _fill(y, tr, name, src, max_gap, notes)
        return np.interp(t, tr, y)

    speed = continuous("v")
    _check_speed(speed, plant, src)
    tensions = np.array([continuous(f"T_{j}") for j in range(n + 1)])
    _check_tensions(tensions, plant, src)
    comps = np.array([continuous(f"dl_{k}") for k in range(2, n + 1)])
    _check_compensator(comps, plant, src, "dl")
    commands = None
    if all(f"u_{k}" in columns for k in range(2, n + 1)):
        if all(np.isfinite(np.asarray(columns[f"u_{k}"], float)).mean() > 0.99
               for k in range(2, n + 1)):
            commands = np.array([_hold(np.asarray(columns[f"u_{k}"], float), tr, t)
                                 for k in range(2, n + 1)])
            _check_compensator(commands, plant, src, "u")
        else:
            notes.append("columns u_k have empty cells: compensator commands rebuilt "
                         "from the measured positions dl_k instead")
    _check_time_unit(tr, columns, plant, speed, src)
    marks = {}
    for k in range(2, n + 1):
        e = np.asarray(columns[f"e_{k}"], dtype=float)
        keep = np.isfinite(e)
        tk, ek = tr[keep], e[keep]
        _check_marks(tk, ek, k, plant, speed, t, src, notes)
        marks[k] = (tk, ek)
    return MeasuredData(source=src, t=t, t0=t0, dt=dt, n_units=n, speed=speed,
                        tensions=tensions, compensators=comps, commands=commands,
                        marks=marks, notes=tuple(notes))


def _sample_grid(t: np.ndarray, has_mark: np.ndarray) -> tuple[float, np.ndarray]:
    """Sample period of a record and its rows at register-mark instants.

    A logger writes a mark in the first sample row after it (every row on
    one grid); ``regctl simulate`` writes a mark between two sample rows in
    a row of its own at the mark's instant.  The rows without marks tell
    them apart: when they all lie on one grid and some mark rows do not,
    the period is theirs and the rows off it are mark instants.  Otherwise
    the period is the median step and no row is set apart.

    Returns
    -------
    dt : float
        Sample period [s].
    event : numpy.ndarray of bool
        Rows at mark instants off the sample grid.
    """
    dt = float(np.median(np.diff(t)))
    none = np.zeros(len(t), dtype=bool)
    free = t[~has_mark]
    if not has_mark.any() or len(free) < 3:
        return dt, none
    span = float(free[-1] - free[0])
    dt_free = span / max(1.0, round(span / float(np.median(np.diff(free)))))
    phase = (t - free[0]) / dt_free
    # on the grid: to the precision of the times written (12 digits)
    tol = (1e-11 * float(np.max(np.abs(t))) + 1e-12) / dt_free
    off = np.abs(phase - np.rint(phase)) > tol
    if off[~has_mark].any() or not off[has_mark].any():
        return dt, none
    return dt_free, off & has_mark


def _fill(y: np.ndarray, t: np.ndarray, name: str, src: str, max_gap: float,
          notes: list[str]) -> np.ndarray:
    """Interpolate short runs of empty cells; refuse long ones."""
    ok = np.isfinite(y)
    if ok.all():
        return y
    if not ok.any():
        raise DataFileError(f"{src}: column '{name}' has no values: expected a number in "
                            "every row of a continuous signal")
    bad = ~ok
    edges = np.diff(np.concatenate([[0], bad.astype(int), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    longest, where = 0.0, 0
    for s, e in zip(starts, ends, strict=True):
        lo = t[s - 1] if s > 0 else t[s]
        hi = t[e] if e < len(t) else t[e - 1]
        if hi - lo > longest:
            longest, where = hi - lo, s
    if longest > max_gap:
        raise DataFileError(
            f"{src}: column '{name}': {longest:.3g} s of empty cells from data row "
            f"{where + 1} (t = {t[where]:.6g} s): expected gaps of at most {max_gap:g} s "
            "in a continuous signal; split the record there")
    notes.append(f"column {name}: {int(bad.sum())} empty cells in {len(starts)} runs "
                 f"(longest {longest:.3g} s) filled by linear interpolation")
    return np.interp(t, t[ok], y[ok])


def _hold(y: np.ndarray, tr: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Zero-order hold of a command sampled at ``tr`` onto ``t``."""
    ok = np.isfinite(y)
    tr, y = tr[ok], y[ok]
    idx = np.clip(np.searchsorted(tr, t + 1e-9, side="right") - 1, 0, len(tr) - 1)
    return y[idx]


def _check_speed(v: np.ndarray, plant: Plant, src: str) -> None:
    lo, hi = plant.line.min_speed, plant.line.max_speed
    med = float(np.median(v))
    if not (0.5 * lo <= med <= 1.5 * hi):
        hint = ""
        if 0.5 * lo * 60 <= med <= 1.5 * hi * 60:
            hint = "; the values look like m/min: divide by 60"
        elif 0.5 * lo * 1e3 <= med <= 1.5 * hi * 1e3:
            hint = "; the values look like mm/s: divide by 1000"
        raise DataFileError(
            f"{src}: column 'v': median {med:.4g}: expected a web speed in m/s within the "
            f"plant's operating range [{lo:g}, {hi:g}] m/s{hint}")
    if not (lo <= v[0] <= hi * (1 + 1e-9)):
        raise DataFileError(
            f"{src}: column 'v': first value {v[0]:.4g} m/s: expected a speed in the "
            f"plant's operating range [{lo:g}, {hi:g}] m/s at the start of the record "
            "(the model is trimmed there)")


def _check_tensions(T: np.ndarray, plant: Plant, src: str) -> None:
    ref = plant.line.infeed_tension
    for j, Tj in enumerate(T):
        med = float(np.median(Tj))
        if not (0.1 * ref <= med <= 10 * ref):
            hint = ""
            if 0.1 * ref <= med * 1e3 <= 10 * ref:
                hint = "; the values look like kN: multiply by 1000"
            elif 0.1 * ref <= med / 1e3 <= 10 * ref:
                hint = "; the values look like mN: divide by 1000"
            raise DataFileError(
                f"{src}: column 'T_{j}': median {med:.4g}: expected a web tension in N "
                f"near the plant's set-point {ref:g} N (0.1x to 10x){hint}")
        if np.min(Tj) <= 0:
            i = int(np.argmin(Tj))
            raise DataFileError(
                f"{src}: column 'T_{j}', sample {i + 1}: {Tj[i]:.4g} N: expected a "
                "positive tension (a web carries no compression)")


def _check_compensator(X: np.ndarray, plant: Plant, src: str, stem: str) -> None:
    for i, x in enumerate(X):
        k = i + 2
        stroke = plant.unit(k - 1).compensator_stroke
        peak = float(np.max(np.abs(x)))
        if peak > 2 * stroke:
            hint = ("; the values look like um or mm written in a metres column"
                    if peak > 100 * stroke else "")
            raise DataFileError(
                f"{src}: column '{stem}_{k}': |value| up to {peak:.4g}: expected a "
                f"compensator position in m within the stroke +-{stroke:g} m{hint}")


def _check_time_unit(tr: np.ndarray, columns: Mapping[str, np.ndarray], plant: Plant,
                     speed: np.ndarray, src: str) -> None:
    """Refuse a time column that is not in seconds, judged by the register
    marks: one arrives per repeat of its cylinder, circumference / speed
    seconds apart.  Marks ~1000 (~60) times further apart than that on the
    file's clock mean a time in milliseconds (minutes would be 60 times
    closer)."""
    v = float(np.median(speed))
    for k in range(2, plant.n_units + 1):
        e = np.asarray(columns[f"e_{k}"], dtype=float)
        tk = tr[np.isfinite(e)]
        if len(tk) < 5 or v <= 0:
            continue
        ratio = float(np.median(np.diff(tk))) / (plant.unit(k).circumference / v)
        for unit, factor in (("milliseconds", 1e3), ("minutes", 1 / 60)):
            if 0.7 * factor <= ratio <= 1.5 * factor:
                raise DataFileError(
                    f"{src}: column 't': the register marks of e_{k} are "
                    f"{np.median(np.diff(tk)):.4g} apart on its clock, {ratio:.4g} times the "
                    f"{plant.unit(k).circumference / v:.4g} s one repeat of cylinder {k} takes "
                    f"at the measured {v:.4g} m/s: expected seconds, the time looks like "
                    f"{unit}: " + ("divide t by 1000" if factor > 1 else "multiply t by 60"))
        return


def _check_marks(tk: np.ndarray, ek: np.ndarray, k: int, plant: Plant, speed: np.ndarray,
                 t: np.ndarray, src: str, notes: list[str]) -> None:
    circ = plant.unit(k).circumference
    expected = float(np.trapezoid(speed, t) / circ)
    if len(tk) < max(10, 0.2 * expected):
        raise DataFileError(
            f"{src}: column 'e_{k}': {len(tk)} register marks: expected about "
            f"{expected:.0f} (one per repeat of cylinder {k}, {circ:.4g} m, at the "
            "measured speed); the register sensor of that colour was not recording")
    peak = float(np.max(np.abs(ek - np.median(ek))))
    if peak > MAX_REGISTRATION_M:
        hint = ("; the values look like um written in a metres column: multiply by 1e-6"
                if peak > 1.0 else
                "; the values look like mm written in a metres column: multiply by 1e-3"
                if peak > 0.02 else "")
        raise DataFileError(
            f"{src}: column 'e_{k}': registration error varies by up to {peak:.4g}: "
            f"expected metres, within +-{MAX_REGISTRATION_M:g} m (a few mm) of its "
            f"median{hint}")
    drop = 1.0 - len(tk) / max(expected, 1.0)
    if drop > 0.02:
        notes.append(f"column e_{k}: {len(tk)} marks, about {100 * drop:.0f} % fewer than "
                     "one per repeat (sensor dropouts); the missing marks are skipped")


def _revolution_lines(data: MeasuredData, plant: Plant, x: np.ndarray, fc: float
                      ) -> np.ndarray:
    """The once- and twice-per-revolution lines of ``x`` above ``fc`` [Hz]: sin/cos
    of the cylinder angles (from the measured speed) fitted by least squares.
    They are imposed with the low-passed infeed tension so that a line the
    press puts into span 0 (an eccentric cylinder 1) is not cut by the filter,
    while the load-cell noise above ``fc`` is."""
    radii = sorted({u.cylinder_radius for u in plant.units})
    dist = np.cumsum(data.speed) * data.dt
    cols = []
    for r in radii:
        if float(np.median(data.speed)) / (2 * math.pi * r) <= fc:
            continue
        for m in (1, 2):
            cols += [np.cos(m * dist / r), np.sin(m * dist / r)]
    if not cols:
        return np.zeros_like(x)
    H = np.column_stack(cols)
    keep = data.t >= min(5.0, 0.1 * data.duration)
    xm = x[keep] - np.mean(x[keep])
    coef = np.linalg.lstsq(H[keep] - H[keep].mean(axis=0), xm, rcond=None)[0]
    return (H - H[keep].mean(axis=0)) @ coef


def driving_inputs(data: MeasuredData, plant: Plant) -> dict[str, np.ndarray]:
    """Model inputs on ``data.t`` from the measured signals.

    * ``v_ref``: the drive's speed reference.  The measured web speed at
      cylinder 1 also carries what the effects do to that cylinder (wind-up,
      slip); fed back as the reference, the model would count it twice.  So
      when the low-passed speed stays within ``STEADY_SPEED`` of its median
      the reference is that constant; otherwise (speed changes) it is the
      speed low-pass filtered at 0.2 Hz, and ``a_ref`` its derivative
      (acceleration feed-forward);
    * ``T0_ref``: the measured infeed tension, low-pass filtered at twice the
      pull-roll tension-loop bandwidth, plus its cylinder-revolution lines:
      the diagnosis model imposes it on span 0
      (:func:`regctl.diagnose.channels.pin_infeed`);
    * ``u_k``: the measured commands if present, else commands that make the
      first-order compensator servo reproduce the measured positions,
      u = dl + (d dl/dt) / omega_c (the servo's inverse).

    Returns
    -------
    dict
        Model input name -> values on ``data.t``.
    """
    from scipy.signal import butter, sosfiltfilt

    fs = 1.0 / data.dt

    def lowpass(x: np.ndarray, fc: float) -> np.ndarray:
        fc = min(fc, 0.45 * fs)
        sos = butter(2, fc, fs=fs, output="sos")
        # pad with the edge values so the filter has no start/end transient
        pad = min(len(x) - 1, int(3 * fs / fc))
        xp = np.concatenate([np.full(pad, x[0]), x, np.full(pad, x[-1])])
        return sosfiltfilt(sos, xp)[pad:pad + len(x)]

    v = lowpass(data.speed, 0.2)
    med = float(np.median(data.speed))
    if np.max(np.abs(v - med)) <= STEADY_SPEED * med:
        v = np.full_like(v, med)  # steady running: the drive's reference is constant
    out = {"v_ref": v, "a_ref": np.gradient(v, data.dt)}
    f_tension = plant.pull_rolls.tension_bandwidth / (2 * math.pi)
    fc = max(2.0 * f_tension, 0.3)
    T0 = data.tensions[0]
    lines = _revolution_lines(data, plant, T0, fc)
    out["T0_ref"] = lowpass(T0 - lines, fc) + lines  # the filter must not see the lines
    for i, k in enumerate(range(2, data.n_units + 1)):
        if data.commands is not None:
            out[f"u{k}"] = data.commands[i]
        else:
            wc = plant.unit(k - 1).compensator_bandwidth
            dl = lowpass(data.compensators[i], min(wc / (2 * math.pi), 2.0))
            out[f"u{k}"] = dl + np.gradient(dl, data.dt) / wc
    return out

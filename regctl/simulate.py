"""The nonlinear press simulator: scenario in, :class:`SimulationResult` out.

The loop follows the split the physics suggests (see ``integrator.py`` and
``registration.py``): a compiled ODE core advanced in chunks, a history of
what eq 1 needs recorded at record ends, the registration error evaluated
from that history in material coordinates, and the controller called at its
own instants with what a real controller sees (sampled marks, load cells,
line speed).
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__
from .controller import Controller, Observation
from .errors import SimulationDiverged, SimulationTooLarge
from .fileio import atomic_write_many
from .integrator import CompiledModel, compile_model
from .model import PressModel, crank_frequency, structure_key
from .plant import Plant
from .progress import Progress
from .registration import History, registration_error, sensor_read_times
from .scenarios import START_MODES, Scenario
from .trim import OperatingPoint, trim

#: Stiffness margin: RK4 is stable for |lambda h| < 2.78; we keep |lambda h| <= 2.
STABILITY_FACTOR = 2.0

_COMPILED: dict[tuple, CompiledModel] = {}

#: Largest share of the machine's physical memory one simulation may plan to use
MEMORY_FRACTION = 0.5


def physical_memory() -> float:
    """The machine's physical memory [bytes] (8 GiB if the OS does not say)."""
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return 8.0 * 2**30


def _size(n: float) -> str:
    for unit, scale in (("EB", 1e18), ("PB", 1e15), ("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{n / 1e3:.3g} kB"


#: Streams of the sensors' noise under a run's seed (``default_rng(seed)``
#: itself draws the scenario's infeed tension)
_MARK_STREAM, _TENSION_STREAM = 1, 2


class SensorDraws:
    """The sensors' random draws of one run, keyed by what is measured.

    Mark ``n`` of colour ``k`` (the n-th revolution of its cylinder) gets the
    same noise and dropout draw whenever it is read, so the marks a closed
    loop saw are the marks its result reports, and runs of one seed that
    differ only in the controller or a plant effect read the same noise on
    the same marks (common random numbers: their difference is the design's
    or the effect's, not the noise's).  The load cells draw once per
    controller call, from a stream of their own.
    """

    #: marks per block of draws (a block is made when first needed)
    BLOCK = 512

    def __init__(self, seed: int):
        self.seed = int(seed)
        self._blocks: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._tension = np.random.default_rng([self.seed, _TENSION_STREAM])

    def marks(self, k: int, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Standard normal noise and uniform dropout draws of marks ``n``
        (integers) of colour ``k``."""
        n = np.asarray(n, dtype=np.int64)
        z, u = np.empty(len(n)), np.empty(len(n))
        blk, pos = np.divmod(n, self.BLOCK)
        for b in np.unique(blk):
            key = (int(k), int(b))
            if key not in self._blocks:
                # SeedSequence takes entropy >= 0: zigzag the block number
                zb = 2 * int(b) if b >= 0 else -2 * int(b) - 1
                g = np.random.default_rng([self.seed, _MARK_STREAM, int(k), zb])
                self._blocks[key] = (g.standard_normal(self.BLOCK), g.random(self.BLOCK))
            sel = blk == b
            z[sel], u[sel] = self._blocks[key][0][pos[sel]], self._blocks[key][1][pos[sel]]
        return z, u

    def tensions(self, n: int) -> np.ndarray:
        """Standard normal draws of the ``n`` load cells at one call."""
        return self._tension.standard_normal(n)



#: Stream of the electronic line shaft's noise under a run's seed
_ELS_STREAM = 3


def els_noise(plant: Plant, n_rec: int, seed: int) -> np.ndarray:
    """Noise inputs of an electronic line shaft, one value per record [rad].

    Row 0 is the virtual master's angle jitter as every cylinder sees it,
    white Gaussian with RMS ``master_jitter``; rows 1..N the quantisation
    error of each cylinder's encoder, modelled as measurement noise (not as a
    deterministic quantiser, which the linearisation could not differentiate):
    uniform on [-q/2, q/2], variance q^2/12, q = ``encoder_resolution``,
    independent per record and cylinder.  Both are held over a record and
    drawn from a stream of their own under ``seed``.

    Parameters
    ----------
    plant : Plant
        An electronic-line-shaft press.
    n_rec : int
        Records of the run.
    seed : int

    Returns
    -------
    numpy.ndarray
        Shape (N + 1, n_rec).
    """
    servo = plant.servo
    if servo is None:
        raise ValueError(f"{plant.source}: no electronic line shaft ([drive] kind)")
    rng = np.random.default_rng([int(seed), _ELS_STREAM])
    jit = servo.master_jitter * rng.standard_normal(n_rec)
    enc = servo.encoder_resolution * (rng.random((plant.n_units, n_rec)) - 0.5)
    return np.vstack([jit[None, :], enc])


#: Process cache of registered references (they depend on the plant's
#: parameters and the starting point only).
_REFERENCES: dict[tuple, dict[int, float]] = {}


def registered_reference(sim: Simulator, op: OperatingPoint, cm: CompiledModel, h: float
                         ) -> dict[int, float]:
    """The register reference an operator sets before production [m per colour].

    The press runs open loop at the operating point ``op`` (its speed and
    tensions held) until the trim's start-up transient has died out (four
    transport delays of the longest span and the slowest pull-roll loop),
    then for one cycle of the doctor blades' cranks; the reference of
    colour k is its mean register error over that cycle, which the
    operator's register trim (a constant phase of cylinder k) removes.
    With the blades on several crank periods, the mean is over the
    longest period times the number of periods (at most 8) that makes
    every crank's cycle whole to 1 %; without periodic effects the press
    is steady and the reference is its (zero) error.
    """
    model, pl = sim.model, sim.plant
    key = (structure_key(pl), pl.fingerprint(), float(op.speed), tuple(np.round(op.x, 15)),
           tuple(op.w), cm.substeps)
    if key in _REFERENCES:
        return dict(_REFERENCES[key])
    N, dt_rec = pl.n_units, pl.simulation.record_step
    v = max(op.speed, 1e-3)
    tau = max(pl.span_length(j) for j in range(1, N)) / v
    settle = 4.0 * tau + 4.0 / pl.pull_rolls.tension_bandwidth + 5.0
    periods = sorted({1.0 / crank_frequency(pl, k, v) for k in range(1, N + 1)
                      if model.doctor[k - 1]})
    cycle = 0.0
    if periods:
        longest = periods[-1]
        for n in range(1, 9):
            cycle = n * longest
            if all(abs(cycle / q - round(cycle / q)) < 0.01 * cycle / q for q in periods):
                break
    elif any(model.ecc):
        cycle = max(2 * np.pi * pl.unit(k).cylinder_radius for k in range(1, N + 1)) / v * 10
    n_rec = int(math.ceil((settle + cycle) / dt_rec))
    WT = np.ascontiguousarray(np.tile(op.w, (n_rec, 1)))
    p = model.P.numeric
    YT = np.empty((n_rec + 1, len(cm.record_names)))
    YT[0] = np.asarray(cm.output(op.x, op.w, p)).ravel()
    x = cm.run(op.x.copy(), WT, p, h, YT[1:])
    sim._check(x, n_rec * dt_rec, YT[-1], cm.record_names)
    t_rec = np.arange(n_rec + 1) * dt_rec
    hist = History(t_rec, {n: YT[:, i] for i, n in enumerate(cm.record_names)})
    n_cycle = max(1, int(round(cycle / dt_rec)))
    te = t_rec[-n_cycle - 1:]
    errors = registration_error(hist, model, te)
    ref = {k: float(np.trapezoid(e, te) / (te[-1] - te[0])) if cycle else float(e[-1])
           for k, e in errors.items()}
    _REFERENCES[key] = ref
    return dict(ref)


def compiled_for(model: PressModel, substeps: int) -> CompiledModel:
    """Compiled step functions for the model's structure (process cache)."""
    use_c = os.environ.get("REGCTL_NO_CC", "") in ("", "0")
    key = (structure_key(model.plant), substeps, use_c)
    if key not in _COMPILED:
        _COMPILED[key] = compile_model(model, substeps, use_c=use_c)
    return _COMPILED[key]


@dataclass
class SimulationResult:
    """Outcome of one simulation.

    Attributes
    ----------
    plant, scenario : Plant, Scenario
    seed : int
    t : numpy.ndarray
        Output time grid [s].
    signals : dict[str, numpy.ndarray]
        CSV columns on ``t`` (see :data:`SIGNAL_UNITS` for units).  A mark
        column ``e_k`` holds only the marks read at a grid instant (to the
        12 digits the CSV writes); every other mark is a row of ``events``.
    marks : dict[int, tuple[numpy.ndarray, numpy.ndarray]]
        Register-mark samples of colour k: (times [s], measured error [m]).
    history : History
        Every recorded output on the record grid.
    info : dict
        Step size, wall time, stick-slip events, controller calls, ...
    events : dict[str, numpy.ndarray]
        The same columns as ``signals`` at the instants where a register
        mark was read between two grid instants (empty if none).  The CSV
        interleaves these rows with the grid's, so that output sampling
        never moves or drops a mark: every mark the result counts is in
        the file at its own time.
    """

    plant: Plant
    scenario: Scenario
    seed: int
    t: np.ndarray
    signals: dict[str, np.ndarray]
    marks: dict[int, tuple[np.ndarray, np.ndarray]]
    history: History
    info: dict = field(default_factory=dict)
    events: dict[str, np.ndarray] = field(default_factory=dict)

    def unit_of(self, name: str) -> str:
        """Physical unit of a signal name."""
        return SIGNAL_UNITS[name.split("_")[0]]

    def registration(self, k: int) -> np.ndarray:
        """True (continuous) registration error of colour k [m] on ``t``."""
        return self.signals[f"etrue_{k}"]

    def _table(self) -> tuple[list[str], np.ndarray]:
        """Columns and rows of the output: the grid and the mark events, by time."""
        cols = list(self.signals)
        rows = np.column_stack([self.signals[c] for c in cols])
        if self.events and len(self.events["t"]):
            ev = np.column_stack([self.events[c] for c in cols])
            rows = np.concatenate([rows, ev])
            rows = rows[np.argsort(rows[:, cols.index("t")], kind="stable")]
        return cols, rows

    def to_csv(self, path: str | Path, extra: dict | None = None) -> Path:
        """Write the CSV (SI units, marks empty between samples) and its sidecar
        JSON (``<stem>.json``, with the entries of ``extra`` added, e.g. the
        gains file that ran), both atomically.  Returns the CSV path."""
        path = Path(path)
        cols, rows = self._table()
        atomic_write_many({path: lambda f: _write_csv(f, cols, rows)},
                          manifest=path.with_suffix(".json"), meta=self._meta(cols, extra),
                          indent=2)
        return path

    def to_parquet(self, path: str | Path, extra: dict | None = None) -> Path:
        """Write the output as Parquet (pyarrow; the CSV's columns and rows,
        float64 at full precision, NaN where the CSV is empty: the marks between
        samples) with the same sidecar JSON, both atomically.  Returns the path."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        path = Path(path)
        cols, rows = self._table()
        table = pa.table({c: rows[:, i] for i, c in enumerate(cols)})
        sink = pa.BufferOutputStream()
        pq.write_table(table, sink)
        data = sink.getvalue().to_pybytes()

        def write(f):
            f.flush()
            f.buffer.write(data)

        atomic_write_many({path: write}, manifest=path.with_suffix(".json"),
                          meta=self._meta(cols, extra), indent=2)
        return path

    def _meta(self, cols: list[str], extra: dict | None) -> dict:
        return {
            "regctl_version": __version__,
            "plant": self.plant.name,
            "plant_source": self.plant.source,
            "plant_sha256": self.plant.text_hash,
            "scenario": self.scenario.name,
            "scenario_description": self.scenario.description,
            # what ran, not only its name: a user's scenario file may change
            "scenario_parameters": self.scenario.parameters(),
            "duration_s": float(self.t[-1]) if len(self.t) else 0.0,
            "output_dt_s": self.info.get("output_dt_s"),
            # marks are events: a row at each mark's own instant between the grid's
            "mark_rows": int(len(self.events["t"])) if self.events else 0,
            "seed": self.seed,
            "units": {c: SIGNAL_UNITS[c.split("_")[0]] for c in cols},
            "info": {k: v for k, v in self.info.items() if _jsonable(v)},
            **(extra or {}),
        }  # the sidecar records the data file's sha256: what marks the pair as regctl's

    def after(self, t0: float, scenario: Scenario) -> SimulationResult:
        """The result from ``t0`` on, with time re-based to ``t - t0`` (the
        warm-up cut off): signals, marks and history, and ``scenario`` (the
        scenario on its own clock) in place of the delayed one that ran."""
        keep = self.t >= t0 - 1e-9
        sig = {c: (v[keep] - t0 if c == "t" else v[keep]) for c, v in self.signals.items()}
        marks = {k: (tk[tk >= t0 - 1e-9] - t0, ek[tk >= t0 - 1e-9])
                 for k, (tk, ek) in self.marks.items()}
        events = {}
        if self.events:
            ev = self.events["t"] >= t0 - 1e-9
            events = {c: (v[ev] - t0 if c == "t" else v[ev]) for c, v in self.events.items()}
        h = self.history
        hk = h.t >= t0 - 1e-9
        hist = History(h.t[hk] - t0, {n: y[hk] for n, y in h.data.items()},
                       {n: h.at_origin(n) for n in h.data}, dict(h.reference))
        info = {**self.info, "warmup_s": float(t0)}
        return SimulationResult(self.plant, scenario, self.seed, sig["t"], sig, marks, hist, info,
                                events)

    def summary(self) -> str:
        """A few lines for the terminal (µm and m/min for display only)."""
        N = self.plant.n_units
        lines = [
            f"plant {self.plant.name} ({N} units), scenario {self.scenario.name}, "
            f"{self.t[-1]:.1f} s"
            + (f" (after {self.info['warmup_s']:.1f} s of warm-up)"
               if self.info.get("warmup_s") else "")
            + f" simulated in {self.info['wall_time_s']:.2f} s "
            f"({self.info['realtime_factor']:.0f}x real time, "
            f"step {1e3 * self.info['step_s']:.2f} ms)",
            f"line speed {60 * self.signals['v'][0]:.1f} -> {60 * self.signals['v'][-1]:.1f} m/min",
            "colour  peak |e| [µm]  RMS e [µm]  marks",
        ]
        for k in range(2, N + 1):
            e = self.signals[f"etrue_{k}"]
            lines.append(f"{k:6d}  {1e6 * np.max(np.abs(e)):12.2f}  "
                         f"{1e6 * np.sqrt(np.mean(e ** 2)):10.2f}  {len(self.marks[k][0]):5d}")
        if self.info.get("slip_fraction", 0) > 0:
            lines.append(f"web slipped {100 * self.info['slip_fraction']:.2f} % of the time "
                         "at some nip")
        return "\n".join(lines)


SIGNAL_UNITS = {"t": "s", "v": "m/s", "T": "N", "eps": "-", "e": "m", "etrue": "m",
                "dl": "m", "u": "m", "w": "rad/s",
                # cooling rollers (issue 26): tension downstream of the roller, roller speed
                "Td": "N", "vc": "m/s"}


def _jsonable(v) -> bool:
    try:
        json.dumps(v)
        return True
    except TypeError:
        return False


#: Significant digits of the CSV's time column (the other columns get 10):
#: enough to keep a mark's instant apart from the grid's next to it
TIME_DIGITS = 12


def time_key(t: np.ndarray) -> np.ndarray:
    """Times as the CSV writes them (``TIME_DIGITS`` significant digits)."""
    return np.array([float(f"{x:.{TIME_DIGITS}g}") for x in np.ravel(t)])


def _write_csv(f, cols: list[str], rows: np.ndarray) -> None:
    w = csv.writer(f)
    w.writerow(cols)
    it = cols.index("t") if "t" in cols else -1
    for r in rows:
        cells = ["" if not math.isfinite(v) else f"{v:.10g}" for v in r]
        if it >= 0:
            cells[it] = f"{r[it]:.{TIME_DIGITS}g}"
        w.writerow(cells)


def _new_revolution(Y: np.ndarray, rows: list[int], lo: int, hi: int) -> bool:
    """Whether any cylinder angle in ``rows`` of the records ``Y[:, lo:hi+1]``
    crosses a whole revolution (where a register mark is printed)."""
    rev = np.floor(Y[rows, lo:hi + 1] / (2 * np.pi))
    return bool(np.any(np.diff(rev, axis=1) > 0))


class Simulator:
    """Nonlinear simulator of one press.

    Parameters
    ----------
    plant : Plant
    """

    def __init__(self, plant: Plant):
        self.plant = plant
        self.model = PressModel(plant)

    # ------------------------------------------------------------------
    def size_estimate(self, duration: float, output_dt: float) -> dict[str, float]:
        """What a run of ``duration`` [s] sampled every ``output_dt`` [s] holds.

        Returns
        -------
        dict
            ``records`` (record steps), ``rows`` (output rows), ``memory_bytes``
            (the record history, the inputs, and the output columns about three
            times over while they are built and written) and ``csv_bytes``
            (about 14 characters per cell).
        """
        model = self.model
        n_rec = duration / self.plant.simulation.record_step + 1.0
        rows = duration / output_dt + 1.0
        n_hist = len(model.output_names)  # an upper bound of the recorded outputs
        n_in = len(model.layout.inputs)
        n_cols = 2 + 2 * (self.plant.n_units + 1) + 5 * (self.plant.n_units - 1) + \
            self.plant.n_units
        memory = 8.0 * (n_rec * (n_hist + 2 * n_in) + 3.0 * rows * n_cols)
        return {"records": n_rec, "rows": rows, "columns": float(n_cols),
                "memory_bytes": memory, "csv_bytes": 14.0 * rows * n_cols}

    def check_size(self, duration: float, output_dt: float) -> None:
        """Refuse a run whose history and output would not fit in memory
        (:class:`~regctl.errors.SimulationTooLarge`, with the figures), before
        anything is allocated.  The limit is half the machine's physical
        memory (:data:`MEMORY_FRACTION`)."""
        est = self.size_estimate(duration, output_dt)
        limit = MEMORY_FRACTION * physical_memory()
        if est["memory_bytes"] <= limit:
            return
        dt_rec = self.plant.simulation.record_step
        per_s = 8.0 * len(self.model.output_names) / dt_rec
        cols = est["columns"]
        # the longest duration at this output step, and the output step this duration needs
        longest = limit / (per_s + 24.0 * cols / output_dt)
        room = limit - per_s * duration
        finest = 24.0 * cols * duration / room if room > 0 else math.inf
        advice = (f"with output_dt = {output_dt:g} s at most {longest:.3g} s fit"
                  + (f"; over {duration:.4g} s an output_dt of at least {finest:.3g} s does"
                     if math.isfinite(finest) else
                     f"; {duration:.4g} s does not fit at any output step (the record "
                     f"history alone is {_size(per_s * duration)})"))
        raise SimulationTooLarge(
            f"a run of {duration:.4g} s (duration and warm-up) with an output row every "
            f"{output_dt:.4g} s is {est['records']:.3g} records of the model and "
            f"{est['rows']:.3g} output rows of {cols:.0f} columns: about "
            f"{_size(est['memory_bytes'])} of memory and {_size(est['csv_bytes'])} of CSV; "
            f"this machine's limit is {_size(limit)} (half its memory): {advice}")

    def step_size(self, op: OperatingPoint) -> tuple[float, int]:
        """RK4 step and substeps per record from the stiffest eigenvalue."""
        sim = self.plant.simulation
        rho = self.model.stiffest_rate(op.x, op.w)
        h_max = min(sim.max_step, STABILITY_FACTOR / rho)
        m = max(1, math.ceil(sim.record_step / h_max - 1e-9))
        return sim.record_step / m, m

    def run(
        self,
        scenario: Scenario,
        *,
        duration: float | None = None,
        seed: int = 0,
        controller: Controller | None = None,
        commands: Callable[[np.ndarray], np.ndarray] | None = None,
        inputs: dict[str, Callable[[np.ndarray], np.ndarray]] | None = None,
        output_dt: float = 0.01,
        progress: bool = False,
        substeps: int | None = None,
        warmup: float = 0.0,
        start: str | None = None,
    ) -> SimulationResult:
        """Simulate ``scenario``.

        Parameters
        ----------
        scenario : Scenario
        duration : float, optional
            Overrides the scenario's duration [s].
        seed : int
            Seed of every random thing (tension noise, sensor noise, dropout).
        controller : Controller, optional
            Closed-loop registration controller; default: compensators still.
        commands : callable, optional
            Open-loop compensator commands ``u(t) -> array (N-1, len(t))`` [m]
            (only without a controller).
        inputs : dict, optional
            Replace scenario inputs by measured ones: model input name
            (``v_ref``, ``a_ref``, ``T0_ref``, ``TN_ref``, ``u2``..``uN``,
            ``dC0``..``dCN`` the spans' relative compliance changes) ->
            ``f(t) -> array`` evaluated at the middle of every record.  Used to
            drive the model with production data.  The initial state is the
            trim at ``v_ref`` of t = 0 and ``T0_ref``/``TN_ref`` of t = 0.
        output_dt : float
            Output sample period [s].
        progress : bool
            Show a progress bar on the terminal.
        substeps : int, optional
            RK4 steps per record (default: from the stiffness); for
            convergence studies.
        warmup : float
            Seconds run before the scenario's t = 0 at its initial conditions
            (the controller running, disturbances not yet started), cut off
            from the result, whose clock is the scenario's.  A register
            controller on a press runs continuously; this lets its estimator
            settle (e.g. lock onto the doctor-blade phase) before the
            disturbance, as it would have in production.
        start : {"registered", "trim"}, optional
            How the press starts (default: the scenario's ``start``).
            ``registered``: as an operator leaves it, the register trimmed so
            that the open-loop error has zero mean over a doctor-blade cycle
            at the starting speed (:func:`registered_reference`).  ``trim``:
            the register zeroed at the t = 0 trim (crank angle 0), which
            leaves a constant offset of the blades' running mean (the start
            before registered starts existed).
        """
        if warmup:
            if not warmup > 0 or not math.isfinite(warmup):
                raise ValueError(f"warmup must be >= 0 s, got {warmup!r}")
            if commands is not None or inputs:
                raise ValueError("warmup works with scenario inputs and a controller only, "
                                 "not with open-loop commands or measured inputs")
            full = self.run(scenario.delayed(warmup),
                            duration=None if duration is None else float(duration) + warmup,
                            seed=seed, controller=controller, output_dt=output_dt,
                            progress=progress, substeps=substeps, start=start)
            return full.after(warmup, scenario)
        pl, model = self.plant, self.model
        scenario.check(pl)
        T_end = scenario.duration if duration is None else float(duration)
        if T_end <= 0:
            raise ValueError(f"duration must be > 0 s, got {T_end}")
        if not output_dt > 0:
            raise ValueError(f"output_dt must be > 0 s, got {output_dt}")
        self.check_size(T_end, output_dt)
        rng = np.random.default_rng(seed)
        draws = SensorDraws(seed)
        N = pl.n_units
        inputs = dict(inputs or {})
        unknown = set(inputs) - set(model.layout.inputs)
        if unknown:
            raise ValueError(f"unknown model inputs {sorted(unknown)}; known: "
                             f"{', '.join(model.layout.inputs)}")
        v0 = scenario.initial_speed(pl)
        T0_0, TN_0 = None, None
        if "v_ref" in inputs:
            v0 = float(np.asarray(inputs["v_ref"](np.array([0.0])))[0])
            pl.check_speed(v0, "measured line speed at t = 0")
        if "T0_ref" in inputs:
            T0_0 = float(np.asarray(inputs["T0_ref"](np.array([0.0])))[0])
        if "TN_ref" in inputs:
            TN_0 = float(np.asarray(inputs["TN_ref"](np.array([0.0])))[0])
        start = scenario.start if start is None else start
        if start not in START_MODES:
            raise ValueError(f"start = {start!r}: expected one of {', '.join(START_MODES)}")
        op = trim(model, v0, infeed_tension=T0_0, exit_tension=TN_0)
        h, m = self.step_size(op)
        if substeps is not None:
            m = substeps
            h = pl.simulation.record_step / m
        cm = compiled_for(model, m)
        reference = (registered_reference(self, op, cm, h) if start == "registered" else {})
        dt_rec = pl.simulation.record_step
        n_rec = int(math.ceil(T_end / dt_rec - 1e-9))
        t_rec = np.arange(n_rec + 1) * dt_rec  # record ends (0 = initial)

        # exogenous inputs per record (held over [t_i, t_i+1], taken at the middle)
        tm = t_rec[:-1] + 0.5 * dt_rec
        W = np.zeros((len(model.layout.inputs), n_rec))
        ii = model.layout.input_index
        v_ref, a_ref = scenario.speed_profile(pl, tm)
        W[ii["v_ref"]] = v_ref
        W[ii["a_ref"]] = a_ref
        W[ii["T0_ref"]] = scenario.infeed_tension(pl, tm, rng)
        W[ii["TN_ref"]] = pl.line.exit_tension
        if scenario.splice_time is not None:
            # web length through nip 1 until the splice arrives (S_1(0) = 0)
            vt, _ = scenario.speed_profile(pl, np.linspace(0, scenario.splice_time, 2001))
            W[ii["splice_at"]] = np.trapezoid(vt, dx=scenario.splice_time / 2000)
            W[ii["splice_depth"]] = scenario.splice_depth
        else:
            W[ii["splice_at"]] = 1e30
        if model.electronic:  # ELS noise: master jitter, encoder quantisation
            W[[ii["jit"]] + [ii[f"enc{k}"] for k in range(1, N + 1)]] = els_noise(pl, n_rec,
                                                                                   seed)
        if commands is not None:
            if controller is not None:
                raise ValueError("give either a controller or open-loop commands, not both")
            U = np.asarray(commands(tm), dtype=float).reshape(N - 1, n_rec)
            for k in range(2, N + 1):
                W[ii[f"u{k}"]] = U[k - 2]
        for name, fun in inputs.items():
            W[ii[name]] = np.asarray(fun(tm), dtype=float).reshape(n_rec)
        p = model.P.numeric
        names = cm.record_names
        WT = np.ascontiguousarray(W.T)  # rows: records (the compiled code's layout)
        YT = np.empty((n_rec + 1, len(names)))
        YT[0] = np.asarray(cm.output(op.x, W[:, 0], p)).ravel()
        x = op.x.copy()
        bar = Progress(T_end, "simulating", enabled=progress and T_end > 30)
        wall0 = time.perf_counter()
        ctrl_calls = 0
        if controller is None:
            seg = max(1, int(round(10.0 / dt_rec)))  # 10 s per call for the bar
            i = 0
            while i < n_rec:
                j = min(n_rec, i + seg)
                x = cm.run(x, WT[i:j], p, h, YT[i + 1:j + 1])
                self._check(x, t_rec[j], YT[j], names)
                bar.update(t_rec[j])
                i = j
        else:
            # the drive's ramp generator, as a controller on the line sees it
            # (not known when the line speed is a measured input)
            drive = None if "v_ref" in inputs else (lambda t: scenario.speed_command(pl, t))
            ctrl_calls = self._closed_loop(controller, cm, x, WT, YT, t_rec, p, h, draws, bar,
                                            scenario.mark_dropout, drive, reference)
            W = WT.T
        wall = time.perf_counter() - wall0
        bar.close()
        Y = YT.T
        hist = History(t_rec, {n: Y[i] for i, n in enumerate(names)}, reference=reference)
        return self._result(scenario, seed, hist, W, t_rec, output_dt, draws, {
            "start": start,
            "register_reference_m": {str(k): v for k, v in reference.items()},
            "step_s": h, "substeps": m, "record_step_s": dt_rec,
            "wall_time_s": wall, "realtime_factor": T_end / max(wall, 1e-9),
            "compiled": cm.compiled, "controller_calls": ctrl_calls,
            "trim_iterations": op.iterations,
        })

    # ------------------------------------------------------------------
    def _closed_loop(self, controller, cm, x, WT, YT, t_rec, p, h, draws, bar,
                     dropout: float, drive=None, reference=None) -> int:
        pl, model = self.plant, self.model
        N = pl.n_units
        ii = model.layout.input_index
        names = cm.record_names
        dt_rec = pl.simulation.record_step
        n_rec = WT.shape[0]
        every = max(1, int(round(controller.sample_time / dt_rec)))
        controller.reset(N, float(WT[0, ii["v_ref"]]))
        Y = YT.T
        # marks are searched in the records not yet scanned; the registration
        # integrals need a window of history reaching back beyond tau_1
        v_min = max(pl.line.min_speed, 1e-3)
        span_max = max(pl.span_length(j) for j in range(1, N)) + max(
            pl.unit(k).compensator_stroke for k in range(1, N))
        offset = pl.sensor.sensor_offset
        window = int(math.ceil((2.0 * span_max / v_min + 2.0 * offset / v_min + 2.0) / dt_rec))
        scanned = 0
        origin = {n: float(Y[r, 0]) for r, n in enumerate(names) if n.startswith("arc")}
        # a chunk in which no cylinder starts a new revolution (within the
        # sensor's lead before the last scan) has no mark to read: skip the
        # window's history and the scan there (about two chunks in three)
        th_rows = [names.index(f"th_p{k}") for k in range(2, N + 1)]
        lead_recs = int(math.ceil((offset / v_min + 2.0 * dt_rec) / dt_rec)) + 1
        u = np.zeros(N - 1)
        # the cranks' angles less their phases, from the shaft encoder: the
        # motor angle th_m = Anom_1 n_1 / r_1 through each crank's gearing
        u1 = pl.unit(1)
        row_a = names.index("Anom1")
        # (given for engaged blades only: a drive whose blades are lifted has no
        # line to cancel)
        crank_per_arc = np.array([u1.gear_ratio / (u1.cylinder_radius * pl.unit(k).crank_gear_ratio)
                                  for k in range(1, N + 1)
                                  if pl.effect("doctor_blade").enabled])
        calls = 0
        i = 0
        while i < n_rec:
            mu, mt, me = [], [], []
            if i > scanned and not _new_revolution(Y, th_rows, max(0, scanned - lead_recs), i):
                scanned = i
            if i > scanned:
                lo = max(0, i - window)
                hist = History(t_rec[lo:i + 1], {n: Y[r, lo:i + 1] for r, n in enumerate(names)},
                               origin=origin, reference=dict(reference or {}))
                marks, _ = self._marks(hist, draws, dropout,
                                       after=float(t_rec[scanned]) if scanned else -np.inf)
                scanned = i
                for k, (tk, ek) in marks.items():
                    mu += [k] * len(tk)
                    mt += list(tk)
                    me += list(ek)
            T_meas = np.array([Y[names.index(f"T{j}"), i] for j in range(N + 1)])
            T_meas = T_meas + pl.sensor.tension_noise * draws.tensions(N + 1)
            ref, target, rate, start = (np.nan,) * 4 if drive is None else drive(float(t_rec[i]))
            obs = Observation(t=float(t_rec[i]), mark_unit=np.array(mu, dtype=int),
                              mark_time=np.array(mt), mark_error=np.array(me),
                              tensions=T_meas, line_speed=float(Y[names.index("V1"), i]),
                              speed_reference=ref, speed_target=target, speed_rate=rate,
                              speed_ramp_start=start, crank_angles=crank_per_arc * Y[row_a, i])
            u_new = np.asarray(controller.step(obs), dtype=float).ravel()
            if u_new.shape != (N - 1,):
                raise ValueError(f"controller returned {u_new.shape}, expected ({N - 1},)")
            if np.all(np.isfinite(u_new)):
                u = u_new
            # a non-finite command is never passed on: the last finite one is held
            calls += 1
            j = min(n_rec, i + every)
            for k in range(2, N + 1):
                WT[i:j, ii[f"u{k}"]] = u[k - 2]
            x = cm.run(x, WT[i:j], p, h, YT[i + 1:j + 1])
            self._check(x, t_rec[j], YT[j], names)
            bar.update(t_rec[j])
            i = j
        return calls

    def _check(self, x: np.ndarray, t: float, y: np.ndarray, names: list[str]) -> None:
        bad = ~np.isfinite(x)
        eps = np.array([y[i] for i, n in enumerate(names) if n.startswith("eps")])
        if bad.any() or np.any(np.abs(eps) > 0.1):
            states = self.model.layout.states
            offenders = {states[i]: float(x[i]) for i in np.flatnonzero(bad)[:8]}
            for i, n in enumerate(names):
                if n.startswith("eps") and abs(y[i]) > 0.1:
                    offenders[n] = float(y[i])
            raise SimulationDiverged(
                f"simulation of {self.plant.name} diverged at t = {t:.4f} s: "
                f"{', '.join(f'{k} = {v:.4g}' for k, v in offenders.items())}. "
                "A strain beyond 10 % or a non-finite state means the web broke or the "
                "integration went unstable: check the plant's stiffnesses against "
                "[simulation] max_step, and the controller's commands",
                time=t, state=offenders)

    # ------------------------------------------------------------------
    def _marks(self, hist: History, draws: SensorDraws, dropout: float,
               after: float = -np.inf
               ) -> tuple[dict[int, tuple[np.ndarray, np.ndarray]], dict[int, int]]:
        """Register-mark samples: one per repeat of cylinder k, printed at
        nip k and read by the sensor ``[sensor] sensor_offset`` of web path
        downstream (noise, resolution, random dropout).

        A mark's time is when the sensor reads it; its value the register
        at nip k when it was printed (both colours' marks are stretched
        alike on the way).  Only marks read after ``after`` [s] and by the
        end of ``hist`` are reported (the closed loop passes a window of
        the history reaching back beyond tau_1, with the t = 0 values in
        ``hist.origin``).  The noise and dropout are ``draws``' for each
        mark's revolution number.  Returns the samples per colour and the
        number of repeats seen (kept or dropped).
        """
        sens = self.plant.sensor
        v_min = max(self.plant.line.min_speed, 1e-3)
        lead = sens.sensor_offset / v_min + 2.0 * self.plant.simulation.record_step
        out, seen = {}, {}
        for k in range(2, self.plant.n_units + 1):
            th = hist[f"th_p{k}"]
            rev = np.floor(th / (2 * np.pi))
            idx = np.flatnonzero(np.diff(rev) > 0)
            idx = idx[hist.t[idx + 1] > after - lead]
            if len(idx):
                target = (rev[idx] + 1) * 2 * np.pi
                frac = (target - th[idx]) / (th[idx + 1] - th[idx])
                tk = hist.t[idx] + frac * (hist.t[idx + 1] - hist.t[idx])
                tr = sensor_read_times(hist, k, tk, sens.sensor_offset)
                new = np.isfinite(tr) & (tr > after)
                idx, tk, tr = idx[new], tk[new], tr[new]
            seen[k] = len(idx)
            if len(idx) == 0:
                out[k] = (np.zeros(0), np.zeros(0))
                continue
            ek = registration_error(hist, self.model, tk, units=(k,))[k]
            z, draw = draws.marks(k, rev[idx].astype(np.int64) + 1)
            ek = ek + sens.mark_noise * z
            if sens.mark_resolution > 0:
                ek = np.round(ek / sens.mark_resolution) * sens.mark_resolution
            keep = draw >= dropout
            out[k] = (tr[keep], ek[keep])
        return out, seen

    def _columns(self, t: np.ndarray, hist: History, W: np.ndarray, t_rec: np.ndarray
                 ) -> dict[str, np.ndarray]:
        """The CSV's columns at times ``t`` (mark columns empty)."""
        pl, model = self.plant, self.model
        N = pl.n_units
        ii = model.layout.input_index
        sig: dict[str, np.ndarray] = {"t": t, "v": np.interp(t, t_rec, hist["V1"])}
        for j in range(N + 1):
            sig[f"T_{j}"] = np.interp(t, t_rec, hist[f"T{j}"])
        for j in range(N + 1):
            sig[f"eps_{j}"] = np.interp(t, t_rec, hist[f"eps{j}"])
        for k in range(2, N + 1):
            sig[f"e_{k}"] = np.full(len(t), np.nan)
        etrue = registration_error(hist, model, t) if len(t) else {}
        tm = t_rec[:-1] + 0.5 * (t_rec[1] - t_rec[0])
        for k in range(2, N + 1):
            sig[f"etrue_{k}"] = etrue[k] if len(t) else np.zeros(0)
        for k in range(2, N + 1):
            sig[f"dl_{k}"] = np.interp(t, t_rec, hist[f"dl{k}"])
        for k in range(2, N + 1):
            sig[f"u_{k}"] = np.interp(t, tm, W[ii[f"u{k}"]]) if len(tm) else np.zeros(len(t))
        for k in range(1, N + 1):
            sig[f"w_{k}"] = np.interp(t, t_rec, hist[f"om_p{k}"])
        for j in model.cooled:  # cooled print spans: sub-span T_j is the load cell's
            sig[f"Td_{j}"] = np.interp(t, t_rec, hist[f"Td{j}"])
            sig[f"vc_{j}"] = np.interp(t, t_rec, hist[f"Vc{j}"])
        return sig

    def _result(self, scenario, seed, hist, W, t_rec, output_dt, draws, info
                ) -> SimulationResult:
        pl = self.plant
        N = pl.n_units
        n_out = int(math.floor(t_rec[-1] / output_dt + 1e-9))
        t = np.arange(n_out + 1) * output_dt
        sig = self._columns(t, hist, W, t_rec)
        marks, _ = self._marks(hist, draws, scenario.mark_dropout)
        # Marks are events: one read at a grid instant (as the CSV writes
        # times) goes into that row, every other one into a row of its own
        # at its instant -- never moved to the next grid row, never dropped.
        placed = {}
        off_grid = []
        for k in range(2, N + 1):
            tk = marks[k][0]
            key = time_key(tk)
            near = np.clip(np.rint(tk / output_dt).astype(np.int64), 0, len(t) - 1)
            on = key == time_key(t[near]) if len(tk) else np.zeros(0, bool)
            placed[k] = (near, on, key)
            off_grid.append(key[~on])
        ev_t = np.unique(np.concatenate(off_grid)) if off_grid else np.zeros(0)
        events = self._columns(ev_t, hist, W, t_rec) if len(ev_t) else {}
        for k in range(2, N + 1):
            near, on, key = placed[k]
            ek = marks[k][1]
            sig[f"e_{k}"][near[on]] = ek[on]
            if len(ev_t):
                events[f"e_{k}"][np.searchsorted(ev_t, key[~on])] = ek[~on]
        stuck = [hist[n] for n in hist.data if n.startswith("stuck")]
        info["slip_fraction"] = float(np.mean(np.min(stuck, axis=0) < 0.5)) if stuck else 0.0
        info["output_dt_s"] = float(output_dt)
        return SimulationResult(pl, scenario, seed, t, sig, marks, hist, info, events)


def simulate(plant: Plant, scenario: Scenario, **kwargs) -> SimulationResult:
    """Simulate ``scenario`` on ``plant`` (see :meth:`Simulator.run`)."""
    return Simulator(plant).run(scenario, **kwargs)


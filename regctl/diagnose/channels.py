"""Residual channels: the measured signals and the model driven by the measured inputs.

Channels are the span tensions T_1..T_N (load cells; T_0 drives the model
and is not a residual channel) and the register marks e_2..e_N:

* tensions are low-pass filtered and decimated to a few Hz (enough for the
  fastest kinematic line, once per cylinder revolution at the maximum speed)
  by the same linear operation on data and model, so residual = decimated
  data - decimated model exactly;
* marks are compared mark by mark: the model's marks are sampled as its own
  sensor would (once per repeat of its cylinder), and each measured mark is
  paired with the model mark nearest in time, so dropouts need no special
  handling.

:class:`ModelDriver` simulates a plant with noise-free sensors driven by the
measured inputs (:func:`regctl.diagnose.data.driving_inputs`), at a step that
resolves the stick-slip events when a nip can slip (:func:`slip_resolved`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.signal import resample_poly

from ..plant import Plant
from ..scenarios import Scenario
from ..simulate import Simulator
from .data import MeasuredData, driving_inputs

#: Seconds simulated past the end of a part so decimation has no edge effect.
EDGE_PAD_S = 5.0

#: Largest integrator step [s] for a plant in which a nip can slip (see
#: :func:`slip_resolved`).
SLIP_MAX_STEP = 5e-4

#: Gain and integral corner of the infeed-tension loop in the diagnosis model,
#: in units of the pull-roll drive bandwidth 1 / tau (see :func:`pin_infeed`).
PIN_GAIN = 3.0
PIN_INTEGRAL = 0.5


def pin_infeed(model, plant: Plant, gain: float = PIN_GAIN,
               integral: float = PIN_INTEGRAL) -> None:
    """Make the model's pull-roll-3 tension loop stiff, so that its T_0 follows
    the measured infeed tension given as set-point.

    The measured T_0 is an input of the diagnosis, but effects downstream
    (a doctor blade moving cylinder 1 through the shaft) also move it; with
    the plant's slow loop the model would then count their effect on T_0
    twice (once through the measured set-point, once through its own
    response).  Imposing T_0 removes that.  The loop, L(s) = w_b (s + w_i) /
    (s (s + V/l_0) (tau s + 1)) with the pull-roll drive lag tau, gets
    w_b = ``gain`` / tau and w_i = ``integral`` / tau (60 and 10 rad/s on the
    shipped presses, 30 times the press's own loop): at the crank frequency
    less than 0.1 % of an effect's own push on T_0 survives, at the cylinder
    revolution (~7 rad/s) about 2 % (measured on hidden-effect data), with a
    phase margin of 15 degrees whatever tau is (the design scales with 1/tau).
    The gains are set on the model's parameter vector (``pull.kp3``,
    ``pull.ki3``); the exit loop (pull roll 4) keeps the plant's gains, T_N
    being a residual channel.
    """
    tau = plant.pull_rolls.drive_time_constant
    P = model.P
    kp = (gain / tau) * plant.pull_rolls.infeed_span_length / plant.web.stiffness
    P.values[P.index("pull.kp3")] = kp
    P.values[P.index("pull.ki3")] = kp * integral / tau


def slip_resolved(plant: Plant) -> Plant:
    """``plant`` with an integrator step of at most :data:`SLIP_MAX_STEP` if
    web slip is on at any nip (unchanged otherwise).

    The stick-slip mode is updated at step ends, so a switching instant is
    located to within one step.  At the 2 ms step the shaft stiffness allows,
    a slip episode that chatters (stick, break loose, stick again every few
    10 ms) ends after a number of cycles that jumps with the inputs: scaling
    the infeed-tension fluctuation of a hidden-slip record by 1 + 1e-6 moved
    the simulated register on the validation part by 1.0-1.3 mark-noise
    levels on 3 of 10 records (1.25 ms and 1 ms: up to 1.5).  At 0.5 ms the
    same perturbation moves it by at most 0.09 noise levels: the slip
    distance is then a continuous function of the inputs and the nip force,
    which is what a fit needs and what the press does.
    """
    if not any(plant.effect("web_slip").at(k) for k in range(1, plant.n_units + 1)):
        return plant
    if plant.simulation.max_step <= SLIP_MAX_STEP:
        return plant
    return replace(plant, simulation=replace(plant.simulation, max_step=SLIP_MAX_STEP))


def decimation_factor(data: MeasuredData, plant: Plant) -> int:
    """Integer factor that brings the tension channels to about
    max(5 Hz, 4 x the fastest cylinder-revolution frequency)."""
    f_rev = max(plant.line.max_speed / u.circumference for u in plant.units)
    fs_target = max(5.0, 4.0 * f_rev)
    return max(1, int(math.floor((1.0 / data.dt) / fs_target)))


def decimate(x: np.ndarray, q: int) -> np.ndarray:
    """Anti-alias filter and keep every q-th sample (linear phase, no delay)."""
    x = np.asarray(x, float)
    if q == 1:
        return x.copy()
    out = x
    left = q
    for f in (5, 4, 3, 2):
        while left % f == 0 and left > 1:
            out = resample_poly(out, 1, f, padtype="line")
            left //= f
    if left > 1:
        out = resample_poly(out, 1, left, padtype="line")
    return out


@dataclass(frozen=True)
class Channels:
    """The measured side of the residuals.

    Attributes
    ----------
    names : list of str
        ``T_1..T_N`` then ``e_2..e_N``.
    kinds : list of str
        ``"tension"`` or ``"mark"``.
    units : list of str
        Physical unit of each channel.
    times : list of numpy.ndarray
        Sample times [s] (decimated grid or measured mark instants).
    measured : list of numpy.ndarray
        Measured values on ``times``.
    fs : list of float
        (Mean) sample rate of each channel [Hz].
    q : int
        Decimation factor of the tension channels.
    """

    names: list[str]
    kinds: list[str]
    units: list[str]
    times: list[np.ndarray]
    measured: list[np.ndarray]
    fs: list[float]
    q: int

    def __len__(self) -> int:
        return len(self.names)


def build_channels(data: MeasuredData, plant: Plant) -> Channels:
    """Arrange the measured record into residual channels."""
    q = decimation_factor(data, plant)
    td = data.t[::q][: len(decimate(data.tensions[1], q))]
    names, kinds, units, times, meas, fs = [], [], [], [], [], []
    for j in range(1, data.n_units + 1):
        names.append(f"T_{j}")
        kinds.append("tension")
        units.append("N")
        y = decimate(data.tensions[j], q)
        times.append(td)
        meas.append(y[: len(td)])
        fs.append(1.0 / (q * data.dt))
    for k in range(2, data.n_units + 1):
        tk, ek = data.marks[k]
        names.append(f"e_{k}")
        kinds.append("mark")
        units.append("m")
        times.append(tk)
        meas.append(ek)
        fs.append(1.0 / float(np.median(np.diff(tk))) if len(tk) > 1 else 1.0)
    return Channels(names, kinds, units, times, meas, fs, q)


@dataclass
class ModelRun:
    """A simulation of one plant aligned to the channels.

    Attributes
    ----------
    plant : Plant
    t_end : float
        Valid up to here [s]; channel values after it are NaN.
    values : list of numpy.ndarray
        Model prediction per channel on ``Channels.times``.
    cylinder_angle : numpy.ndarray
        th_pr,k [rad] of every unit on the data grid, shape (N, len(t)).
    wall_time : float
        Seconds spent integrating.
    history : History
        The simulator's record-grid history (tensions, speeds, ...).
    """

    plant: Plant
    t_end: float
    values: list[np.ndarray]
    cylinder_angle: np.ndarray
    wall_time: float
    history: object = None


def quiet(plant: Plant) -> Plant:
    """The plant with noise-free sensors (the model predicts the noiseless signal).

    On an electronic line shaft that includes the servos' two noise inputs,
    the master's angle jitter and the encoders' quantisation (simulator-only
    draws, :func:`regctl.simulate.els_noise`): a draw of them in the model
    would be one more noise realisation in every residual, not a prediction.
    """
    out = replace(plant, sensor=replace(plant.sensor, mark_noise=0.0, mark_resolution=0.0,
                                        tension_noise=0.0))
    if out.servo is not None:
        out = replace(out, servo=replace(out.servo, master_jitter=0.0, encoder_resolution=0.0))
    return out


class ModelDriver:
    """Runs plants on the measured inputs of one record (the inputs are
    conditioned once).

    Parameters
    ----------
    data : MeasuredData
    plant : Plant
        Used for the input conditioning (servo bandwidths, loop bandwidths).
    channels : Channels
    """

    def __init__(self, data: MeasuredData, plant: Plant, channels: Channels):
        self.data = data
        self.channels = channels
        self.inputs = driving_inputs(data, plant)
        self.n_sims = 0
        self.sim_time = 0.0

    def _input_functions(self) -> dict:
        t = self.data.t
        out = {}
        for name, y in self.inputs.items():
            if name.startswith("u"):
                def hold(tm: np.ndarray, y: np.ndarray = y) -> np.ndarray:
                    i = np.clip(np.searchsorted(t, tm, side="right") - 1, 0, len(t) - 1)
                    return y[i]
                out[name] = hold
            else:
                out[name] = (lambda tm, y=y: np.interp(tm, t, y))
        return out

    def run(self, plant: Plant, t_end: float | None = None) -> ModelRun:
        """Simulate ``plant`` from t = 0 to ``t_end`` (default: the whole record)."""
        data, ch = self.data, self.channels
        full = data.duration
        t_valid = full if t_end is None else min(full, float(t_end))
        t_stop = full if t_end is None else min(full, float(t_end) + EDGE_PAD_S)
        sc = Scenario("measured", "driven by measured inputs", t_stop)
        sim = Simulator(quiet(slip_resolved(plant)))
        pin_infeed(sim.model, plant)
        # the tensions are read from the record grid of the history; a coarse
        # output grid spares the simulator the CSV columns the workflow never uses
        res = sim.run(sc, duration=t_stop, inputs=self._input_functions(),
                      output_dt=min(1.0, t_stop / 4), seed=0)
        self.n_sims += 1
        self.sim_time += res.info["wall_time_s"]
        n = data.n_units
        hist = res.history
        m = int(np.searchsorted(data.t, hist.t[-1] + 1e-9))
        values = []
        for j in range(1, n + 1):
            y = decimate(np.interp(data.t[:m], hist.t, hist[f"T{j}"]), ch.q)
            tt = ch.times[j - 1]
            v = np.full(len(tt), np.nan)
            nd = min(len(y), len(tt))
            v[:nd] = y[:nd]
            if t_valid < full:
                v[tt > t_valid] = np.nan
            values.append(v)
        for k in range(2, n + 1):
            tm, em = res.marks[k]
            tk = ch.times[n + k - 2]
            v = _pair_marks(tk, tm, em, plant.unit(k).circumference
                            / max(float(np.median(data.speed)), 1e-3))
            if t_valid < full:
                v[tk > t_valid] = np.nan
            values.append(v)
        ang = np.array([np.interp(data.t[:m], hist.t, hist[f"th_p{k}"])
                        for k in range(1, n + 1)])
        if m < len(data.t):
            ang = np.pad(ang, ((0, 0), (0, len(data.t) - m)), constant_values=np.nan)
        return ModelRun(plant=plant, t_end=t_valid, values=values, cylinder_angle=ang,
                        wall_time=res.info["wall_time_s"], history=hist)


def _pair_marks(t_meas: np.ndarray, t_model: np.ndarray, e_model: np.ndarray,
                period: float) -> np.ndarray:
    """Model mark value for each measured mark (nearest model mark within
    half a repeat period; NaN if none)."""
    out = np.full(len(t_meas), np.nan)
    if len(t_model) == 0:
        return out
    i = np.clip(np.searchsorted(t_model, t_meas), 1, len(t_model) - 1) if len(t_model) > 1 \
        else np.zeros(len(t_meas), dtype=int)
    if len(t_model) > 1:
        left = t_model[i - 1]
        right = t_model[i]
        i = np.where(np.abs(t_meas - left) <= np.abs(right - t_meas), i - 1, i)
    ok = np.abs(t_model[i] - t_meas) <= 0.5 * period
    out[ok] = e_model[i[ok]]
    return out

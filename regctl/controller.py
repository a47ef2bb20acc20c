"""The controller contract: what a registration controller sees and returns.

A controller sees only what a real one would: register-mark samples (one per
print repeat per colour, some possibly missing), load-cell tensions, the
measured line speed and, where the line's drive gives it, the state of the
drive's speed ramp generator (its present output, the speed it is heading
for and its rate: a press's PLC knows them the moment the operator asks for
a new speed).  It
returns compensator position commands u_2..u_N [m].
The same contract serves the nonlinear simulator and linear plants.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Observation:
    """What the controller receives at one call.

    Attributes
    ----------
    t : float
        Time of the call [s].
    mark_unit, mark_time, mark_error : numpy.ndarray
        Register marks that arrived since the previous call: colour k
        (2..N), the time it was sampled [s] and the measured registration
        error [m].  Missing marks are simply absent.
    tensions : numpy.ndarray
        Load-cell tensions T_0..T_N [N].
    line_speed : float
        Measured web speed at print cylinder 1 [m/s].
    speed_reference : float
        The drive's line-speed reference now (the ramp generator's output)
        [m/s]; NaN: not given.
    speed_target : float
        Speed the drive's ramp generator is heading for [m/s] (the line-speed
        set-point; equal to the present speed when no ramp is asked for).
        NaN: the drive does not give it.
    speed_rate : float
        Magnitude of the ramp generator's rate [m/s^2] (NaN: not given).
    speed_ramp_start : float
        When the ramp towards ``speed_target`` starts (or started) [s]: a
        drive that announces its ramps ahead (a PLC holding a new set-point
        before releasing the ramp) gives it before the ramp starts.  NaN: not
        given, or no ramp asked for.
    crank_angles : numpy.ndarray
        Angle of each unit's doctor-blade crank less its plant-file phase
        (``crank_phase``) [rad], from the drive's shaft encoder and the crank
        gearing, shape (N,); empty: not given.  The doctor blade's torque is
        periodic in it, so crank-synchronous feed-forward
        (:mod:`regctl.design.crankff`) reads it.
    """

    t: float
    mark_unit: np.ndarray
    mark_time: np.ndarray
    mark_error: np.ndarray
    tensions: np.ndarray
    line_speed: float
    speed_reference: float = float("nan")
    speed_target: float = float("nan")
    speed_rate: float = float("nan")
    speed_ramp_start: float = float("nan")
    crank_angles: np.ndarray = field(default_factory=lambda: np.zeros(0))
    extra: dict = field(default_factory=dict)


@runtime_checkable
class Controller(Protocol):
    """Registration controller: ``u = controller.step(observation)``."""

    #: Call period [s].
    sample_time: float

    def reset(self, n_units: int, speed: float) -> None:
        """Prepare for a run of a press with ``n_units`` at ``speed`` [m/s]."""

    def step(self, obs: Observation) -> np.ndarray:
        """Compensator commands u_2..u_N [m] (length N - 1)."""


class HoldController:
    """Compensators held still (``u = 0``): the open-loop reference."""

    sample_time = 0.1

    def __init__(self) -> None:
        self._n = 2

    def reset(self, n_units: int, speed: float) -> None:
        self._n = n_units

    def step(self, obs: Observation) -> np.ndarray:
        return np.zeros(self._n - 1)

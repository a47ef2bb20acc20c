"""Run-time MPC: the coupled Kalman filter plus the condensed OSQP problem of
:mod:`regctl.design.mpc`, solved once per print repeat."""

from __future__ import annotations

import time

import numpy as np

from ..plant import Plant
from .coupled import CoupledController
from .mpc import MPCProblem, MPCWeights, fallback_command


class MPCController(CoupledController):
    """Rate-constrained MPC scheduled over speed (nearest grid speed).

    The prediction model is the LQG's design model, started from the Kalman
    estimate; its disturbance states (infeed tension, blade harmonics) are
    propagated over the horizon with their own dynamics, which is the
    measured-disturbance feed-forward from the load cells.  The QP of every
    grid speed is built and factorised here, once; a repeat only updates its
    linear cost and bounds.

    Parameters
    ----------
    doc : dict
        The design document (``regctl design`` of an ``mpc`` spec).
    plant : Plant
        The press (stroke and rate limits of the compensators).
    fail_every : int, optional
        Testing only: force a solver failure at every n-th solve (0: never).

    Attributes
    ----------
    fallbacks : int
        Solves that did not succeed (the safe command was used instead).
    statuses : dict[str, int]
        OSQP status counts.
    solve_times : list[float]
        Wall time of every solve [s] (bounds, linear cost, OSQP).
    iterations : list[int]
        OSQP iterations of every solve.
    """

    def __init__(self, doc: dict, plant: Plant, *, fail_every: int = 0):
        super().__init__(doc, plant)
        o = doc["mpc"]
        self.w = MPCWeights(q_error=o["q_error"], q_integral=o["q_integral"],
                            r_input=o["r_input"], r_rate=o["r_rate"],
                            soft_penalty=o["soft_penalty"], e_max=o["e_max_m"])
        self.horizons = [int(e["horizon"]) for e in self.entries]
        self.problems = [MPCProblem(d, horizon=h, stroke=self.limit.stroke, weights=self.w)
                         for d, h in zip(self.designs, self.horizons, strict=True)]
        self.statuses: dict[str, int] = {}
        self.solve_times: list[float] = []
        self.iterations: list[int] = []
        self.fail_every = fail_every
        self._n_solves = 0
        self._plan: np.ndarray | None = None

    def _on_switch(self) -> None:
        self._plan = None

    def _new_target(self, period: float) -> np.ndarray:
        prob = self.problems[self.j]
        rate_step = self.limit.rate * period
        t0 = time.perf_counter()
        self._n_solves += 1
        if self.fail_every and self._n_solves % self.fail_every == 0:
            cmd, status, plan, iters = None, "forced failure (test)", None, 0
        else:
            # the filter's state holds the previous command u_{-1} = self.target
            sol = prob.solve(self.filter.x, rate_step)
            cmd, status, plan, iters = sol.command, sol.status, sol.plan, sol.iterations
            # the QP's commands are about the design's steady point (CoupledController.u_off)
            if cmd is not None:
                cmd = cmd + self.u_off
                plan = None if plan is None else plan + self.u_off
        self.solve_times.append(time.perf_counter() - t0)
        self.iterations.append(iters)
        self.statuses[status] = self.statuses.get(status, 0) + 1
        if cmd is None:
            self.fallbacks += 1
            cmd = fallback_command(self.target, self._plan, self.limit.stroke, rate_step)
            self._plan = None
        else:
            self._plan = plan
        return cmd

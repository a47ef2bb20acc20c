"""Run-time MPC: the coupled Kalman filter plus the OSQP problem of
:mod:`regctl.design.mpc`, solved once per print repeat."""

from __future__ import annotations

import numpy as np

from ..plant import Plant
from .coupled import CoupledController
from .mpc import MPCProblem, MPCWeights, fallback_command


class MPCController(CoupledController):
    """Rate-constrained MPC scheduled over speed (nearest grid speed).

    The prediction model is the design model's plant part; the estimated
    disturbance states (infeed tension, blade harmonics) are propagated
    over the horizon with their own dynamics, which is the measured-
    disturbance feed-forward from the load cells.

    Attributes
    ----------
    fallbacks : int
        Solves that did not succeed (the safe command was used instead).
    statuses : dict[str, int]
        OSQP status counts.
    solve_times : list[float]
        Wall time of every solve [s].
    """

    def __init__(self, doc: dict, plant: Plant, *, fail_every: int = 0):
        super().__init__(doc, plant)
        o = doc["mpc"]
        self.w = MPCWeights(q_error=o["q_error"], r_input=o["r_input"], r_rate=o["r_rate"],
                            soft_penalty=o["soft_penalty"], e_max=o["e_max_m"])
        self.horizons = [int(e["horizon"]) for e in self.entries]
        self.q_integral = float(o.get("q_integral", 0.02))
        self.problems: dict[int, MPCProblem] = {}
        self.statuses: dict[str, int] = {}
        self.solve_times: list[float] = []
        self.fail_every = fail_every  # testing: force a failure every n-th solve
        self._n_solves = 0
        self._plan = None

    def _problem(self, j: int, period: float) -> MPCProblem:
        if j not in self.problems:
            d = self.designs[j]
            n = d.n_plant
            # prediction state: plant x, error integrator q, disturbance states
            idx = self._pred_index(d)
            A = d.A[np.ix_(idx, idx)]
            B = d.B[idx]
            C = np.zeros((d.n_e, len(idx)))
            C[:, :n] = d.Cm[:d.n_e, :n]
            Cq = np.zeros((d.n_e, len(idx)))
            Cq[:, n:n + d.n_e] = np.eye(d.n_e)
            G = np.zeros((len(idx), 1))
            self.problems[j] = MPCProblem(A, B, G, C, horizon=self.horizons[j],
                                          stroke=self.limit.stroke,
                                          rate_step=self.limit.rate * period, w=self.w,
                                          Cextra=Cq, q_extra=self.q_integral)
        return self.problems[j]

    @staticmethod
    def _pred_index(d) -> np.ndarray:
        n, m = d.n_plant, d.n_u
        return np.r_[np.arange(n), np.arange(n + m, d.A.shape[0])]

    def _on_switch(self) -> None:
        self._plan = None

    def _new_target(self, period: float) -> np.ndarray:
        import time

        j = self.j
        prob = self._problem(j, period)
        d = self.designs[j]
        idx = self._pred_index(d)
        x0 = self.filter.x[idx]
        # the plant state used by the model includes the command held: fold
        # the current command into the first prediction through the bounds
        t0 = time.perf_counter()
        self._n_solves += 1
        if self.fail_every and self._n_solves % self.fail_every == 0:
            cmd, status, plan = None, "forced failure (test)", None
        else:
            cmd, status, plan = prob.solve(x0 + 0.0, self.target, np.zeros(1))
        self.solve_times.append(time.perf_counter() - t0)
        self.statuses[status] = self.statuses.get(status, 0) + 1
        if cmd is None:
            self.fallbacks += 1
            cmd = fallback_command(self.target, self._plan, self.limit.stroke,
                                   self.limit.rate * period)
            self._plan = None
        else:
            self._plan = plan
        return cmd

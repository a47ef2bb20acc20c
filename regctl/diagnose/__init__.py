"""Model-discrepancy workflow: find where the model and measured data disagree,
name the missing effect, add it to the plant and show the gap shrink.

The pieces, each in its own module:

* :mod:`regctl.diagnose.data` reads and validates a measured-data CSV in the
  ``regctl simulate`` schema and turns it into model inputs;
* :mod:`regctl.diagnose.statistics` holds the tests (fit %, NRMSE, whiteness
  after prewhitening with Ljung-Box, residual-input cross-correlation with the
  coloured-input band, coherence with its Beta threshold, Thomson's multitaper
  harmonic F-test and harmonic-family grouping);
* :mod:`regctl.diagnose.channels` drives the model with the measured inputs
  and aligns it with the measured channels (tensions decimated, marks paired);
* :mod:`regctl.diagnose.candidates`, :mod:`~regctl.diagnose.lines` and
  :mod:`~regctl.diagnose.library` are the candidate library: each effect of
  the model switched on at its physical place, its signature obtained from the
  model itself, fitted with :func:`scipy.optimize.least_squares`;
* :mod:`regctl.diagnose.scoring` scores them by delta-BIC on prewhitened
  residuals and calibrates the scores by a parametric bootstrap;
* :mod:`regctl.diagnose.plantfile` writes the augmented plant by editing the
  user's TOML text;
* :mod:`regctl.diagnose.workflow` runs the iterate-add-shrink loop with
  thresholds calibrated by a parametric bootstrap on no-effect data;
* :mod:`regctl.diagnose.report` writes ``index.html`` (the only module that
  imports matplotlib).

Example
-------
>>> from regctl.diagnose import diagnose, read_measured     # doctest: +SKIP
>>> from regctl.plant import load_plant                      # doctest: +SKIP
>>> plant = load_plant("press2")                             # doctest: +SKIP
>>> data = read_measured("measured.csv", plant)              # doctest: +SKIP
>>> result = diagnose(data, plant)                           # doctest: +SKIP
>>> result.effect, result.unit                               # doctest: +SKIP
('doctor_blade', 2)
"""

from __future__ import annotations

from ..errors import OutputExistsError
from .data import MeasuredData, read_measured
from .workflow import DiagnosisConfig, DiagnosisResult, diagnose, write_outputs

__all__ = [
    "DiagnosisConfig",
    "DiagnosisResult",
    "MeasuredData",
    "OutputExistsError",
    "diagnose",
    "read_measured",
    "write_outputs",
]

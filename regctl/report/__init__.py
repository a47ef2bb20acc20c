"""Design reports: ``regctl report``.

One command runs every design on a press, checks its robustness, validates
it on the nonlinear simulator, compares the strategies and writes a folder a
press or controls engineer can hand on::

    DIR/index.html       the report (self-contained; figures beside it)
    DIR/summary.json     every number the page shows, SI units
    DIR/gains/NAME.json  the gains file of each design
    DIR/figures/*.png    the figures
    DIR/report.pdf       optional: summary page and every figure

:func:`build_report` is the entry point; :mod:`~regctl.report.pipeline`
schedules the work, :mod:`~regctl.report.summary` collects the numbers,
:mod:`~regctl.report.figures` draws (the only matplotlib user) and
:mod:`~regctl.report.html` renders the page.
"""

from .output import MARKER, ReportFolderError
from .pipeline import (
    ReportError,
    ReportSettings,
    ScenarioRun,
    build_report,
    default_design_files,
    default_designs,
    default_scenarios,
)

__all__ = ["MARKER", "ReportError", "ReportFolderError", "ReportSettings", "ScenarioRun",
           "build_report", "default_design_files", "default_designs",
           "default_scenarios"]

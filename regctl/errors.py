"""Exceptions raised by regctl.

Every exception subclasses a builtin so that callers can catch it generically
(``except ValueError``) and regctl can still tell its own errors from bugs.
Messages say where (file and key), what was expected, what was found and,
where there is one, the fix.
"""

from __future__ import annotations


class RegctlError(Exception):
    """Base class of every error regctl raises on purpose."""


class PlantFileError(RegctlError, ValueError):
    """A press definition file is missing, malformed or non-physical."""


class ScenarioError(RegctlError, ValueError):
    """A scenario name or scenario file is wrong."""


class DataFileError(RegctlError, ValueError):
    """A measured-data CSV does not follow the ``regctl simulate`` schema."""


class GainsFileError(RegctlError, ValueError):
    """A gains file is not one regctl wrote, is damaged, or does not fit the plant."""


class OutputExistsError(RegctlError, FileExistsError):
    """An output file or folder exists: a user's files are never overwritten."""


class SimulationDiverged(RegctlError, ArithmeticError):
    """The integration produced non-finite or runaway states.

    Attributes
    ----------
    time : float
        Simulated time [s] at which the blow-up was detected.
    state : dict[str, float]
        The offending state components (name -> value).
    """

    def __init__(self, message: str, *, time: float, state: dict[str, float]):
        super().__init__(message)
        self.time = time
        self.state = state


class SimulationTooLarge(RegctlError, ValueError):
    """A simulation's history and output would not fit in memory."""


class CompileError(RegctlError, RuntimeError):
    """Generated C code for the simulator could not be compiled."""


class Interrupted(KeyboardInterrupt):
    """A stop signal (SIGTERM, SIGHUP) received by the command line, raised
    like Ctrl-C so that every clean-up runs (:func:`regctl.fileio.install_signal_handlers`).

    Attributes
    ----------
    signum : int
        The signal's number.
    """

    def __init__(self, signum: int):
        import signal

        self.signum = signum
        super().__init__(signal.Signals(signum).name)

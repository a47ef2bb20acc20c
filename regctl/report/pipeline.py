"""The report pipeline: designs, linear analysis and closed-loop runs -> summary.

Work is a small task graph run on a pool of worker processes (one per core,
BLAS single-threaded in each so that two workers do not fight over two
cores):

* every design starts at once (:func:`regctl.design.engine.design`);
* meanwhile the parent compiles the simulator once (it is cached on disk, so
  that two workers do not compile it at the same time), linearises the press
  once per speed (the union of the design grids, the nominal speed and the
  run speeds; one :class:`regctl.linearize.Linearizer`) and evaluates the
  compensator channels on the designs' frequency grid; every strategy shares
  these;
* the open-loop reference runs start as soon as a worker is free;
* when a design is done, its closed-loop runs (one task per scenario and
  speed) and its linear analysis (loops, margins recomputed from them, linear
  disturbance responses, figures) are queued;
* when a strategy's runs are in, its time-trace figure is queued.

The numbers go into one summary dict (:mod:`regctl.report.summary`), which
the page is rendered from.  Closed-loop figures are those of
:func:`regctl.closedloop.compare` (same metrics, same disturbance onset, the
linear prediction beside each run, the Harris-index run of ``tension-noise``
with the doctor blade off); the runs are made here rather than through
``compare`` because the report also needs the time traces and what each
controller exposes (MPC solver statuses, fallbacks, solve times), which
``compare`` does not return.  ``tests/test_report.py`` checks that the rows
agree.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from ..design.engine import write_gains
from ..design.loops import loop_grid, plant_channels
from ..design.spec import DesignSpec
from ..errors import RegctlError
from ..fileio import check_interrupted
from ..linearize import Linearizer, LinearPlant
from ..plant import Plant
from ..progress import Progress
from ..scenarios import get_scenario
from . import summary as summarise
from . import tasks
from .output import check_target, safe_name, staged_folder

#: Time allowed after a disturbance has crossed the press for the loops to settle [s].
SETTLE_S = 15.0

#: The standard scenarios, in the order the page shows them.
STANDARD = ("steady", "speed-ramp", "tension-step", "tension-noise", "splice", "mark-dropout")


class ReportError(RegctlError, ValueError):
    """The report cannot be made as asked (bad settings, missing designs)."""


@dataclass(frozen=True)
class ScenarioRun:
    """A scenario as the report runs it.

    Attributes
    ----------
    name : str
        Built-in scenario name.
    duration : float or None
        Simulated time [s]; ``None``: the one :func:`default_scenarios`
        chooses for the press.
    reason : str
        Why this duration (shown on the page).
    """

    name: str
    duration: float | None = None
    reason: str = "given by the user"

    def __post_init__(self) -> None:
        get_scenario(self.name)  # unknown names raise ScenarioError with a suggestion
        if self.duration is not None and not (
                isinstance(self.duration, (int, float)) and not isinstance(self.duration, bool)
                and math.isfinite(self.duration) and self.duration > 0):
            raise ReportError(f"scenario {self.name}: duration {self.duration!r}: expected a "
                              "positive number of seconds")


@dataclass(frozen=True)
class ReportSettings:
    """What the report runs, beyond the plant and the designs.

    Attributes
    ----------
    scenarios : tuple of ScenarioRun, optional
        Closed-loop runs; ``None``: every standard scenario with the
        durations of :func:`default_scenarios`.
    speeds : tuple of float, optional
        Line speeds [m/s] of the runs (the speed ramp always spans its own
        range); ``None``: the nominal speed.
    seed : int
        Seed of the runs' random signals.
    workers : int, optional
        Worker processes; ``None``: one per core (``os.cpu_count()``, at most
        8); 1 runs everything in this process.  More than one spawns fresh
        interpreters, so a script calling :func:`build_report` must do so
        under ``if __name__ == "__main__":``.
    linear_duration : float, optional
        Length of the linear disturbance responses [s]; ``None``: that of
        the ``tension-step`` run.
    trace_dt : float
        Time step of the plotted traces [s].
    pdf : bool
        Also write ``report.pdf`` (every figure plus a summary page).
    warmup : float, optional
        Seconds each closed-loop run is preceded by with its controller
        running, not scored; ``None``: :data:`regctl.closedloop.WARMUP_REPEATS`
        print repeats at the run's initial speed.
    ramp_bounds : tuple of RampBound
        Ramp bounds (:mod:`regctl.rampbound`) of this press: every design also
        runs on each bound's ramp under its conditions, and the page shows
        the achieved/bound ratio.
    cross_model : bool
        Also run every design's ``tension-step`` and ``speed-ramp`` on the
        press under the other registration model (eq 19 <-> material
        tracking), shown beside this model's peaks.
    """

    scenarios: tuple[ScenarioRun, ...] | None = None
    speeds: tuple[float, ...] | None = None
    seed: int = 0
    workers: int | None = None
    linear_duration: float | None = None
    trace_dt: float = 0.1
    pdf: bool = False
    warmup: float | None = None
    ramp_bounds: tuple = ()
    cross_model: bool = False

    def __post_init__(self) -> None:
        if self.scenarios is not None and not self.scenarios:
            raise ReportError("no scenarios: give at least one, or None for the standard set")
        if self.workers is not None and (not isinstance(self.workers, int) or self.workers < 1):
            raise ReportError(f"workers = {self.workers!r}: expected an integer >= 1")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ReportError(f"seed = {self.seed!r}: expected an integer >= 0")
        if self.linear_duration is not None and not self.linear_duration > 0:
            raise ReportError(f"linear_duration = {self.linear_duration!r}: expected a "
                              "positive time [s]")
        if self.warmup is not None and not self.warmup >= 0:
            raise ReportError(f"warmup = {self.warmup!r}: expected a time >= 0 s")
        if not self.trace_dt > 0:
            raise ReportError(f"trace_dt = {self.trace_dt!r}: expected a positive time [s]")


def default_scenarios(plant: Plant, blade_hz: float | None) -> tuple[ScenarioRun, ...]:
    """The standard scenarios with durations chosen for this press.

    Each run lasts until its disturbance has crossed the press and the loops
    had :data:`SETTLE_S` to settle, never longer than the scenario's own
    duration; ``tension-noise`` keeps its full length because the Harris
    index needs the variance of ~100 samples per colour.

    Parameters
    ----------
    plant : Plant
    blade_hz : float or None
        Doctor-blade crank frequency at the nominal speed [Hz] (from the
        linear plant), ``None`` when no blade runs.
    """
    v = plant.line.nominal_speed
    N = plant.n_units
    to_last = sum(plant.span_length(j) for j in range(1, N)) / v  # cylinder 1 -> N
    infeed = plant.span_length(0) / v

    def capped(name: str, want: float, reason: str) -> ScenarioRun:
        full = get_scenario(name).duration
        d = float(min(full, math.ceil(want)))
        return ScenarioRun(name, d, reason + ("" if d < full else
                                              f" (capped at the scenario's {full:g} s)"))

    out = []
    if blade_hz:
        out.append(capped("steady", 2.0 / blade_hz,
                          f"two periods of the doctor-blade line ({blade_hz:.4g} Hz at the "
                          "nominal speed)"))
    else:
        out.append(capped("steady", 30.0, "no doctor blade runs: 30 s of sensor noise"))
    ramp = get_scenario("speed-ramp")
    out.append(capped("speed-ramp", ramp.ramp_start + ramp.ramp_duration + SETTLE_S,
                      f"the ramp ({ramp.ramp_start:g} s to "
                      f"{ramp.ramp_start + ramp.ramp_duration:g} s) and {SETTLE_S:g} s after"))
    step = get_scenario("tension-step")
    out.append(capped("tension-step", step.tension_step_time + infeed + to_last + SETTLE_S,
                      f"the step at {step.tension_step_time:g} s, {infeed + to_last:.1f} s "
                      f"for the web to carry it to the last unit, {SETTLE_S:g} s to settle"))
    out.append(ScenarioRun("tension-noise", get_scenario("tension-noise").duration,
                           "full length: the Harris index needs the variance of ~100 "
                           "register samples per colour"))
    splice = get_scenario("splice")
    out.append(capped("splice", float(splice.splice_time) + to_last + SETTLE_S,
                      f"the splice reaches unit 1 at {splice.splice_time:g} s and the last "
                      f"unit {to_last:.1f} s later; {SETTLE_S:g} s to settle"))
    out.append(capped("mark-dropout", 40.0, "40 marks per colour at the nominal speed "
                      "or more, of which ~10 % are dropped"))
    return tuple(out)


#: The default report's designs: the four strategies (the MPC with its
#: feed-forward plan over the drive's ramps, designs/mpc_plan.toml: off a ramp
#: it is designs/mpc.toml, whose loop on press8 is the LQG's), and the
#: minimum-variance LQG that shows how close to the Harris benchmark a coupled
#: design can come (and what leaving the doctor-blade model out costs).
DEFAULT_DESIGNS = ("pid", "pid_crank_ff", "smith", "lqr", "mpc_plan", "lqr_mv")


def _default_design_places() -> list[tuple[Path, bool]]:
    """Where the default designs are looked for, each with whether it is the package's."""
    places: list[tuple[Path, bool]] = []
    try:
        packaged = resources.files("regctl.data").joinpath("designs")
        places.append((Path(str(packaged)), True))
    except (ModuleNotFoundError, TypeError):
        pass
    here = Path(__file__).resolve().parents[2] / "designs"
    places += [(here, False), (Path.cwd() / "designs", False)]
    return places


def _default_design_folder() -> tuple[Path, bool]:
    places = _default_design_places()
    for folder, packaged in places:
        if all((folder / f"{n}.toml").is_file() for n in DEFAULT_DESIGNS):
            return folder, packaged
    raise ReportError(f"the default designs ({', '.join(DEFAULT_DESIGNS)} .toml) were not "
                      "found in "
                      + ", ".join(str(p) for p, _ in places)
                      + "; pass them with --designs FILE ...")


def default_design_files() -> list[Path]:
    """The designs shipped with regctl (:data:`DEFAULT_DESIGNS`).

    Looked for as package data (``regctl/data/designs``), then beside the
    package (``designs/`` of a source checkout), then in ``./designs``.

    Returns
    -------
    list of Path
        The files, in the order of :data:`DEFAULT_DESIGNS`.

    Raises
    ------
    ReportError
        None of those places has them.
    """
    folder, _ = _default_design_folder()
    return [folder / f"{n}.toml" for n in DEFAULT_DESIGNS]


def default_designs() -> list[DesignSpec]:
    """The designs shipped with regctl, loaded, named as a user would name them.

    A design from the package data is named ``<embedded designs/NAME.toml>``
    (as an embedded plant is ``<embedded press8>``), so that a report's
    provenance does not record the absolute path of an installed package;
    one found in a folder is named by its path relative to the working
    directory where it lies under it.  Each carries the SHA-256 of its bytes.

    Returns
    -------
    list of DesignSpec
        In the order of :data:`DEFAULT_DESIGNS`.

    Raises
    ------
    ReportError
        No place has them (see :func:`default_design_files`).
    """
    from ..design.spec import load_design

    folder, packaged = _default_design_folder()
    out = []
    for n in DEFAULT_DESIGNS:
        f = folder / f"{n}.toml"
        if packaged:
            name = f"<embedded designs/{n}.toml>"
        else:
            try:
                name = str(f.relative_to(Path.cwd()))
            except ValueError:
                name = str(f)
        out.append(load_design(f, source=name))
    return out


# -------------------------------------------------------------------- workers
class _Workers:
    """A process pool (or this process when ``n == 1``) with a result queue.

    Results come back through :meth:`next` in completion order, tagged, so
    that finished work can queue what depends on it.
    """

    def __init__(self, n: int):
        self.n = n
        self.results: queue.Queue = queue.Queue()
        self.pending = 0
        self.pool = None
        if n > 1:
            # spawned workers read the environment at start: one BLAS thread each
            saved = {k: os.environ.get(k) for k in _BLAS_VARS}
            os.environ.update({k: "1" for k in _BLAS_VARS})
            # Ctrl-C is the parent's: a worker that starts with SIGINT ignored never
            # raises KeyboardInterrupt, not even while it is still importing (before
            # the initializer runs), so an interrupted report prints no worker traceback
            # (inherited across exec).  Meanwhile SIGINT is also blocked, not only
            # ignored, so that a Ctrl-C in that window stays pending and reaches
            # the parent once its handler is back: ignored alone, it was lost and
            # the report ran to the end.
            # The pool's resource tracker is started first: starting it unblocks
            # SIGINT (multiprocessing.resource_tracker), which would let a pending
            # Ctrl-C be discarded while SIGINT is ignored.
            main = threading.current_thread() is threading.main_thread()
            if main:
                from multiprocessing import resource_tracker

                resource_tracker.ensure_running()
            mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT}) if main else None
            sigint = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
            try:
                ctx = multiprocessing.get_context("spawn")
                self.pool = ctx.Pool(n, initializer=tasks.init_worker)
            finally:
                if main:
                    signal.signal(signal.SIGINT, sigint)
                for k, v in saved.items():
                    if v is None:
                        os.environ.pop(k, None)
                    else:
                        os.environ[k] = v
            if main:
                try:
                    signal.pthread_sigmask(signal.SIG_SETMASK, mask)  # a pending Ctrl-C now
                except KeyboardInterrupt:
                    if self.pool is not None:
                        self.pool.terminate()
                        self.pool.join()
                    raise

    def submit(self, tag: tuple, fn: Callable, *args) -> None:
        self.pending += 1
        if self.pool is None:
            try:
                self.results.put((tag, True, fn(*args)))
            except Exception as err:  # re-raised by next(), like a worker's
                self.results.put((tag, False, err))
            return
        self.pool.apply_async(fn, args, callback=lambda r: self.results.put((tag, True, r)),
                              error_callback=lambda e: self.results.put((tag, False, e)))

    def next(self) -> tuple[tuple, object]:
        check_interrupted()  # a Ctrl-C that CasADi swallowed still stops the report
        tag, ok, value = self.results.get()
        self.pending -= 1
        if not ok:
            raise value  # type: ignore[misc]
        return tag, value

    def __enter__(self) -> _Workers:
        return self

    def __exit__(self, kind, err, tb) -> None:
        if self.pool is not None:
            if kind is None:
                self.pool.close()
            else:
                self.pool.terminate()  # an error or Ctrl-C: stop the work now
            self.pool.join()


_BLAS_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


# ------------------------------------------------------------------- pipeline
@dataclass
class _State:
    docs: dict[str, dict] = field(default_factory=dict)
    design_time: dict[str, float] = field(default_factory=dict)
    runs: dict[str, list[dict]] = field(default_factory=dict)
    linear: dict[str, dict] = field(default_factory=dict)
    figures: dict[str, dict] = field(default_factory=dict)
    expected_runs: int = 0
    pages: dict[tuple[str, str], list] = field(default_factory=dict)  #: PDF figures


def build_report(plant: Plant, specs: Sequence[DesignSpec], out: str | Path, *,
                 settings: ReportSettings | None = None, command: str = "",
                 progress: bool = False) -> dict:
    """Make the report of ``specs`` on ``plant`` in the folder ``out``.

    The report is built in a temporary folder beside ``out`` and renamed
    into place when complete; an existing ``out`` is replaced only if it is
    a regctl report (:mod:`regctl.report.output`).  An error or Ctrl-C
    leaves ``out`` as it was and no temporary folder behind.

    Parameters
    ----------
    plant : Plant
    specs : sequence of DesignSpec
        The designs (names must differ).
    out : str or Path
        Report folder.
    settings : ReportSettings, optional
    command : str
        Command line, for the provenance.
    progress : bool
        Progress bar on the terminal.

    Returns
    -------
    dict
        The summary (also written as ``out/summary.json``).

    Raises
    ------
    ReportError
        Duplicate design names, no designs, a speed outside the plant's range.
    ReportFolderError
        ``out`` exists and is not a regctl report.
    """
    settings = settings or ReportSettings()
    out = Path(out)
    check_target(out)  # before any work: a refusal must not cost a minute
    if not specs:
        raise ReportError("no designs to report on")
    names = [s.name for s in specs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ReportError(f"design names must differ; {', '.join(dup)} appear more than once "
                          "(set [design] name in the design files)")
    if len({safe_name(n) for n in names}) != len(names):
        raise ReportError(f"design names {names} give clashing file names; rename them")
    for spec in specs:
        for v in spec.speeds:
            plant.check_speed(v, f"design {spec.name} grid speed")
    target = out.resolve()
    for src in [plant.source, *(s.source for s in specs)]:
        if Path(src).is_file() and Path(src).resolve().is_relative_to(target):
            raise ReportError(f"{src} lies inside the report folder {out}, which is replaced "
                              "as a whole; move the file or choose another --out")
    run_speeds = tuple(settings.speeds) if settings.speeds else (plant.line.nominal_speed,)
    for v in run_speeds:
        plant.check_speed(v, "report run speed")
    from ..design import strategies  # noqa: F401 - registers the strategies
    from . import html

    t_start = time.perf_counter()
    workers = settings.workers or max(1, min(os.cpu_count() or 1, 8))
    notify = (lambda line: print(f"report: {line}", file=sys.stderr)) if progress else None
    with staged_folder(out, plant.name, notify) as tmp:
        fig_dir = tmp / "figures"
        fig_dir.mkdir()
        (tmp / "gains").mkdir()
        with _Workers(workers) as pool:
            result = _run(plant, list(specs), settings, run_speeds, pool, tmp, fig_dir,
                          command, progress)
        result["checks"] = _model_checks(plant, result, settings, workers, notify)
        result["timing"]["total_s"] = time.perf_counter() - t_start
        summary = summarise.assemble(**result)
        summarise.write_json(summary, tmp / "summary.json")
        (tmp / "index.html").write_text(html.render(summary), encoding="utf-8")
        if settings.pdf:
            from . import figures

            pages = [figures.text_page(html.text_summary(summary), summary["title"])]
            figures.write_pdf(tmp / "report.pdf", pages + result["pages"])
    return summary


def _run(plant: Plant, specs: list[DesignSpec], settings: ReportSettings,
         run_speeds: tuple[float, ...], pool: _Workers, tmp: Path, fig_dir: Path,
         command: str, progress: bool) -> dict:
    st = _State()
    t0 = time.perf_counter()
    grid = sorted({float(v) for s in specs for v in s.speeds} | {plant.line.nominal_speed}
                  | set(run_speeds))
    n_figs = len(specs) + 2  # runs of every strategy and of open loop, the comparison
    n_lin = len(specs)
    # scenarios depend on the blade frequency, known after the nominal linearisation;
    # the bar's total is fixed once they are
    for spec in specs:
        pool.submit(("design", spec.name), tasks.design_task, spec, plant, command)
    _warm_simulators(plant, harris="tension-noise" in {
        sc.name for sc in (settings.scenarios or ())} or not settings.scenarios)
    lin = Linearizer(plant)
    lps: dict[float, LinearPlant] = {}
    for v in grid:
        lps[v] = lin.linearize(v, per_repeat=True)
    blade = lps[plant.line.nominal_speed].blade
    blade_hz = (float(min(blade.frequency)) if blade is not None and plant.effect(
        "doctor_blade").enabled and len(blade.frequency) else None)
    defaults = {sc.name: sc for sc in default_scenarios(plant, blade_hz)}
    scenarios = tuple(
        sc if sc.duration is not None else defaults.get(sc.name) or ScenarioRun(
            sc.name, get_scenario(sc.name).duration, "the scenario's own duration")
        for sc in settings.scenarios) if settings.scenarios else tuple(defaults.values())
    nominal = plant.line.nominal_speed
    jobs = [(sc, v, False) for sc in scenarios
            for v in ((nominal,) if get_scenario(sc.name).ramp_to is not None else run_speeds)]
    # the Harris index needs tension-noise with the doctor blade off (as compare runs it)
    jobs += [(sc, nominal, True) for sc in scenarios if sc.name == "tension-noise"]
    step_run = next((sc for sc in scenarios if sc.name == "tension-step"), None)
    linear_duration = settings.linear_duration or (
        step_run.duration if step_run else defaults["tension-step"].duration)
    st.expected_runs = len(jobs)
    total = len(specs) + (len(specs) + 1) * len(jobs) + n_lin + n_figs
    bar = Progress(total, f"report {plant.name}", enabled=progress)
    done = 0
    channels: dict[float, tuple] = {}
    for v, lp in lps.items():
        w = loop_grid(lp)
        channels[v] = (w, plant_channels(lp, w))
    t_prepare = time.perf_counter() - t0
    for sc, v, harris in jobs:
        pool.submit(("run", "open-loop"), tasks.run_task, plant, "open-loop", None, sc.name, v,
                    sc.duration, settings.seed, settings.trace_dt, lps[v], harris,
                    settings.warmup)
    keep = settings.pdf
    # in the parent while the workers design and run open loop
    interaction, fig = _interaction(plant, lin, lps, fig_dir)
    if keep:
        st.pages[("interaction", "figure")] = [fig]
    while pool.pending:
        tag, value = pool.next()
        done += 1
        bar.update(done)
        kind, name = tag
        if kind == "design":
            doc = value["doc"]
            st.docs[name] = doc
            st.design_time[name] = value["wall_time_s"]
            write_gains(doc, tmp / "gains" / f"{safe_name(name)}.json")
            for sc, v, harris in jobs:
                pool.submit(("run", name), tasks.run_task, plant, name, doc, sc.name, v,
                            sc.duration, settings.seed, settings.trace_dt, lps[v], harris,
                            settings.warmup)
            items = [(i, lps[float(e["speed"])], *channels[float(e["speed"])])
                     for i, e in enumerate(doc["schedule"])]
            pool.submit(("linear", name), tasks.linear_task, plant, name, doc, items,
                        linear_duration, settings.seed, str(fig_dir), safe_name(name), keep)
        elif kind == "run":
            _collect_run(st, name, value)
            if len(st.runs[name]) == st.expected_runs:
                runs = summarise.order_runs(st.runs[name], scenarios)
                file = f"{safe_name(name)}_runs.png"
                pool.submit(("figure", name), tasks.runs_figure_task, str(fig_dir / file), name,
                            runs, plant.n_units, keep, plant.drive.actuator)
                st.figures.setdefault(name, {})["runs"] = file
                if all(len(st.runs.get(s.name, ())) == st.expected_runs for s in specs) and len(
                        st.runs.get("open-loop", ())) == st.expected_runs:
                    table = summarise.comparison_table(st.runs, ["open-loop", *names_of(specs)],
                                                       scenarios)
                    pool.submit(("figure", "comparison"), tasks.comparison_figure_task,
                                str(fig_dir / "comparison.png"), table, keep)
                    st.figures["comparison"] = {"comparison": "comparison.png"}
        elif kind == "linear":
            st.linear[name] = value
            st.pages[(name, "linear")] = value.pop("pages", [])
        elif kind == "figure":
            st.pages[(name, "runs")] = value.get("pages", [])
    bar.close()
    t_total = time.perf_counter() - t0
    return {"plant": plant, "specs": specs, "docs": st.docs, "lps": lps, "runs": st.runs,
            "interaction": interaction,
            "linear": st.linear, "figures": st.figures, "scenarios": scenarios,
            "run_speeds": run_speeds, "settings": settings, "command": command,
            "pages": _page_order(st.pages, names_of(specs)),
            "linear_duration": linear_duration,
            "timing": {"preparation_s": t_prepare, "pipeline_s": t_total,
                       "interaction_s": interaction["report_seconds"],
                       "design_s": st.design_time, "workers": pool.n}}


def _model_checks(plant: Plant, result: dict, settings: ReportSettings, workers: int,
                  notify: Callable | None) -> dict:
    """The checks beyond the standard runs, through :func:`regctl.closedloop.compare`
    (the same jobs and rows as ``regctl compare --ramp-bound`` / ``--cross-model``):
    the ramp's achieved/bound ratios and the peaks on the other registration
    model."""
    from ..closedloop import (
        colour_mean,
        compare,
        other_registration_model,
        ramp_bound_targets,
        registration_label,
    )

    out: dict = {}
    docs = result["docs"]
    if settings.ramp_bounds:
        for b in settings.ramp_bounds:
            if b.plant_fingerprint != plant.fingerprint():
                raise ReportError(f"ramp bound of plant {b.plant!r} ({b.plant_fingerprint}): "
                                  f"expected one of {plant.name!r} ({plant.fingerprint()})")
        if notify:
            notify("the designs on the ramp bounds' ramps")
        rows = compare(plant, docs, scenarios=(), seed=settings.seed, workers=workers,
                       warmup=settings.warmup, bounds=settings.ramp_bounds)
        out["ramp_bound"] = ramp_bound_targets(rows, settings.ramp_bounds)
    if settings.cross_model:
        other = other_registration_model(plant)
        here = [row for r in result["runs"].values() for x in r for row in x["rows"]]
        nominal = plant.line.nominal_speed
        entry = {"press_model": registration_label(plant),
                 "other_model": registration_label(other), "seed": settings.seed,
                 "scenarios": {}}
        for sc in result["scenarios"]:
            if sc.name not in ("tension-step", "speed-ramp"):
                continue
            if notify:
                notify(f"the designs on {sc.name} under the {entry['other_model']} model")
            rows = compare(other, docs, scenarios=(sc.name,), speeds=(nominal,),
                           seed=settings.seed, duration=sc.duration, workers=workers,
                           warmup=settings.warmup)
            this = [r for r in here if r["scenario"] == sc.name
                    and (r["speed"] != r["speed"] or abs(r["speed"] - nominal) < 1e-9)]
            per = {s: {"this_model": colour_mean(this, s, sc.name),
                       "other_model": colour_mean(rows, s, sc.name)}
                   for s in ["open-loop", *docs]}
            best_here = min(docs, key=lambda s: per[s]["this_model"])
            best_there = min(docs, key=lambda s: per[s]["other_model"])
            entry["scenarios"][sc.name] = {"mean_peak_error_m": per, "best_this_model":
                                           best_here, "best_other_model": best_there,
                                           "same_best": best_here == best_there}
        out["cross_model"] = entry
    return out


def _interaction(plant: Plant, lin: Linearizer, lps: dict[float, LinearPlant], fig_dir: Path
                 ) -> tuple[dict, object]:
    """The interaction between units (:mod:`regctl.interaction`) at the press's
    minimum, nominal and maximum speed, from the report's linear plants where
    it has them, and its figure (also returned, for the PDF); ~2 s on press8,
    so always made."""
    from ..interaction import analyse
    from .figures import interaction_figure
    from .summary import jsonable

    t0 = time.perf_counter()
    line = plant.line
    speeds = [line.min_speed, line.nominal_speed, line.max_speed]
    plants = dict(lps)
    for v in speeds:
        if v not in plants:
            plants[v] = lin.linearize(v, per_repeat=True)
    doc = jsonable(analyse(plant, speeds, plants=plants).to_dict())
    fig = interaction_figure(fig_dir / "interaction.png", doc)
    doc["figure"] = "interaction.png"
    doc["report_seconds"] = time.perf_counter() - t0  # with the extra plants and the figure
    return doc, fig


def _page_order(pages: dict[tuple[str, str], list], names: list[str]) -> list:
    """The PDF's figures in the page's order: comparison, open loop, the
    interaction between units, then every strategy's loops and linear
    responses followed by its runs."""
    order = [("comparison", "runs"), ("open-loop", "runs"), ("interaction", "figure")]
    order += [(n, kind) for n in names for kind in ("linear", "runs")]
    return [fig for key in order for fig in pages.get(key, [])]


def _warm_simulators(plant: Plant, *, harris: bool) -> None:
    """Compile the simulator of the press (and of the press with the doctor blade
    off, for the Harris-index run) here, once, while the workers design: the
    compiled model is cached on disk, so the runs then load it instead of
    compiling it in both workers at once."""
    from ..simulate import Simulator

    variants = [plant] + ([plant.with_effect("doctor_blade", enabled=False)]
                          if harris and plant.effect("doctor_blade").enabled else [])
    for p in variants:
        Simulator(p).run(get_scenario("steady"), duration=p.simulation.record_step)


def names_of(specs: Sequence[DesignSpec]) -> list[str]:
    """Design names in the given order."""
    return [s.name for s in specs]


def _collect_run(st: _State, name: str, value: dict) -> None:
    """File one finished run under its strategy."""
    st.runs.setdefault(name, []).append(value)

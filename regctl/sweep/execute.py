"""Plan a sweep's tasks, run the missing ones on Dask, store each as it completes.

Every task's result is written to ``DIR/tasks/<key>.json`` (atomically:
:func:`regctl.fileio.atomic_write_text`) by the client the moment its future
completes, so an interrupted sweep keeps every finished run and a re-run
submits only the keys without a file.  A worker that dies mid-task is the
scheduler's business: it resubmits the task elsewhere (``allowed-failures``);
the result is written under its key once, whichever attempt delivered it, so
nothing is counted twice.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import RegctlError
from ..fileio import atomic_write_text
from .spec import OPEN_LOOP, Sample, SweepSpec
from .tasks import TASK_FORMAT, Task, run_task


class SweepError(RegctlError, RuntimeError):
    """A sweep's task could not be completed on the cluster (its result is missing)."""


@dataclass(frozen=True)
class Planned:
    """A task with the sample it belongs to."""

    sample: int
    task: Task
    key: str


def design_nominal(spec: SweepSpec, out: Path | None = None, *, progress: bool = False
                   ) -> dict[str, dict | None]:
    """Gains of every design on the nominal plant (None: open loop, or redesign).

    Stored in ``DIR/gains/<name>.json`` and reused when the plant and
    design file are the ones they were made from.
    """
    from ..design import strategies  # noqa: F401
    from ..design.engine import _floats, _jsonable, design, load_gains

    docs: dict[str, dict | None] = {}
    for d in spec.designs:
        if d.spec is None or spec.redesign:
            docs[d.name] = None
            continue
        cached = None if out is None else out / "gains" / f"{d.name}.json"
        if cached is not None and cached.is_file():
            try:
                doc = load_gains(cached)
            except ValueError:
                doc = None
            prov = (doc or {}).get("provenance", {})
            if (doc is not None and prov.get("plant_fingerprint") == spec.plant.fingerprint()
                    and prov.get("design_sha256") == d.spec.sha256):
                docs[d.name] = doc
                continue
        if progress:
            print(f"designing {d.name} on the nominal {spec.plant.name}", file=sys.stderr)
        doc = design(d.spec, spec.plant, command="regctl sweep")
        text = json.dumps(_jsonable(doc), indent=1) + "\n"
        if cached is not None:
            atomic_write_text(cached, text)
        # as a re-read gives it (lists, 'inf' restored): the same task keys either way
        docs[d.name] = _floats(json.loads(text))
    return docs


def plan(spec: SweepSpec, samples: list[Sample], docs: dict[str, dict | None]
         ) -> list[Planned]:
    """Every (sample, strategy, scenario, speed, seed) of the sweep, in a fixed order."""
    from ..scenarios import get_scenario

    out = []
    by_name = {d.name: d for d in spec.designs}
    for s in samples:
        for name, entry in by_name.items():
            redo = spec.redesign and entry.spec is not None
            for sc in spec.scenarios:
                ramp = get_scenario(sc).ramp_to is not None
                speeds = (spec.plant.line.nominal_speed,) if ramp else spec.speeds
                for v in speeds:
                    for seed in spec.seeds:
                        t = Task(strategy=name, scenario=sc, speed=float(v), seed=int(seed),
                                 plant=s.plant, doc=None if redo else docs.get(name),
                                 design=entry.spec if redo else None,
                                 duration=spec.duration, warmup=spec.warmup)
                        out.append(Planned(s.id, t, t.key))
    return out


def task_path(out: Path, key: str) -> Path:
    return out / "tasks" / f"{key}.json"


def read_task(out: Path, key: str) -> dict | None:
    """The stored result of ``key`` (None: missing or not this code's)."""
    p = task_path(out, key)
    try:
        doc = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if not isinstance(doc, dict) or doc.get("format") != TASK_FORMAT or doc.get("key") != key:
        return None
    return doc


def store(out: Path, result: dict, task: Task) -> None:
    """Write one task's result under its key (atomically)."""
    doc = {"format": TASK_FORMAT, "key": result["key"],
           "inputs": {"strategy": task.strategy, "scenario": task.scenario,
                      "speed_m_per_s": task.speed, "seed": task.seed,
                      "plant_fingerprint": task.plant.fingerprint(),
                      "duration_s": task.duration, "warmup_s": task.warmup},
           "rows": result["rows"], "elapsed_s": result["elapsed_s"],
           "cpu_s": result.get("cpu_s"),
           "worker": result["worker"]}
    atomic_write_text(task_path(out, result["key"]), json.dumps(doc) + "\n")


@dataclass
class RunStats:
    """What one invocation did."""

    tasks: int = 0  #: distinct tasks of the sweep
    stored_before: int = 0  #: already stored when it started
    computed: int = 0  #: run now
    wall_s: float = 0.0  #: of the execution (cluster start included)
    task_s: list[float] = field(default_factory=list)  #: each computed task's own time
    task_cpu_s: list[float] = field(default_factory=list)  #: and its CPU time
    workers: int = 0

    def to_dict(self) -> dict:
        return {"tasks": self.tasks, "stored_before": self.stored_before,
                "computed": self.computed, "wall_s": self.wall_s, "workers": self.workers,
                "task_time_s_total": float(sum(self.task_s))}


class ProgressLine:
    """``done / running / left`` with an ETA, on stderr (redrawn on a
    terminal, a line per 10 % otherwise)."""

    def __init__(self, total: int, enabled: bool = True):
        self.total, self.enabled = total, enabled
        self.tty = sys.stderr.isatty()
        self.t0 = time.perf_counter()
        self._decile = -1

    def update(self, done: int, running: int, final: bool = False) -> None:
        if not self.enabled or self.total == 0:
            return
        el = time.perf_counter() - self.t0
        left = self.total - done
        eta = f"{el / done * left:.0f} s" if done else "?"
        text = (f"sweep: {done} done, {running} running, {left} left of {self.total}; "
                f"{el:.0f} s elapsed, ETA {eta}")
        if self.tty:
            sys.stderr.write("\r" + text + ("\n" if final else ""))
            sys.stderr.flush()
        elif final or (10 * done) // self.total > self._decile:
            self._decile = (10 * done) // self.total
            print(text, file=sys.stderr, flush=True)


def _local_cluster(n: int):
    from distributed import LocalCluster

    # one single-threaded worker process per core: the simulator is not
    # thread-parallel, and a process per core keeps the GIL out of the way
    return LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                        dashboard_address=":0", silence_logs=logging.CRITICAL)


def execute(planned: list[Planned], out: Path, *, scheduler: str | None = None,
            workers: int | None = None, progress: bool = True,
            retries: int = 2) -> RunStats:
    """Run the tasks of ``planned`` that have no stored result.

    Parameters
    ----------
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a running Dask scheduler; None starts a
        LocalCluster of ``workers`` single-threaded worker processes
        (default: one per core).
    retries : int
        Resubmissions of a task that raised (a task catches its own
        failures, so this covers what it cannot: a lost connection).
    """
    t0 = time.perf_counter()
    unique: dict[str, Task] = {}
    for p in planned:
        unique.setdefault(p.key, p.task)
    missing = {k: t for k, t in unique.items() if read_task(out, k) is None}
    stats = RunStats(tasks=len(unique), stored_before=len(unique) - len(missing))
    if not missing:
        stats.wall_s = time.perf_counter() - t0
        return stats
    from distributed import Client, as_completed

    n = workers or os.cpu_count() or 1
    cluster = None if scheduler else _local_cluster(n)
    try:
        client = Client(scheduler if scheduler else cluster, timeout="30s")
    except OSError as err:
        if cluster is not None:
            cluster.close()
        raise OSError(f"--scheduler {scheduler}: cannot connect to a Dask scheduler there "
                      f"({err}); expected the address of a running `dask scheduler`, "
                      "e.g. tcp://10.0.0.5:8786") from err
    bar = ProgressLine(len(missing), progress)
    try:
        info = client.scheduler_info(n_workers=-1)["workers"]
        stats.workers = len(info)
        threads = sum(int(w.get("nthreads", 1)) for w in info.values()) or 1
        futures = {client.submit(run_task, t, key=f"regctl-sweep-{k}", pure=False,
                                 retries=retries): k for k, t in missing.items()}
        last = 0.0
        done = 0
        for fut in as_completed(futures):
            key = futures[fut]
            try:
                result = fut.result()
            except Exception as err:  # noqa: BLE001 - the cluster's, e.g. KilledWorker
                raise SweepError(
                    f"task {key} ({missing[key].strategy}, {missing[key].scenario}) did not "
                    f"complete on the cluster: {type(err).__name__}: {err}; the {done} tasks "
                    f"finished are stored in {out / 'tasks'}: run the same command again to "
                    "compute only the rest") from err
            store(out, result, missing[key])
            stats.task_s.append(float(result["elapsed_s"]))
            stats.task_cpu_s.append(float(result.get("cpu_s", 0.0)))
            done += 1
            fut.release()
            now = time.perf_counter()
            if now - last > 1.0 or done == len(missing):
                last = now
                try:
                    # tasks a worker holds, at most one per thread is executing
                    running = sum(min(len(v), int(info.get(w, {}).get("nthreads", 1)))
                                  for w, v in client.processing().items())
                except Exception:  # noqa: BLE001 - the progress line only
                    running = 0
                bar.update(done, min(running, threads, len(missing) - done),
                           done == len(missing))
        stats.computed = done
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    stats.wall_s = time.perf_counter() - t0
    return stats


def run_serially(planned: list[Planned]) -> dict[str, dict]:
    """Every distinct task of ``planned`` in this process (a reference, and
    what a test compares the cluster's results with)."""
    results: dict[str, dict] = {}
    for p in planned:
        if p.key not in results:
            results[p.key] = run_task(p.task)
    return results


def rows_of(planned: list[Planned], samples: list[Sample], results: dict[str, dict]
            ) -> list[dict]:
    """The result table's rows: one per run x colour, the sample's drawn
    values beside them, in the plan's order."""
    values = {s.id: s.values for s in samples}
    rows = []
    for p in planned:
        t = p.task
        for r in results[p.key]["rows"]:
            rows.append({"sample": p.sample, **values[p.sample], "strategy": t.strategy,
                         "scenario": t.scenario, "speed": t.speed, "seed": t.seed, **r,
                         "task": p.key})
    return rows


def stored_results(planned: list[Planned], out: Path) -> dict[str, dict]:
    """Every stored result of ``planned`` (all must be there)."""
    results = {}
    for p in planned:
        if p.key not in results:
            doc = read_task(out, p.key)
            if doc is None:
                raise RuntimeError(f"{task_path(out, p.key)}: the result of a task of this "
                                   "sweep is missing after its execution")
            results[p.key] = doc
    return results


__all__ = ["OPEN_LOOP", "Planned", "RunStats", "design_nominal", "execute", "plan",
           "rows_of", "run_serially", "stored_results"]

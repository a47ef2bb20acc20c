"""``regctl sweep``: sampling, validation, and the same rows however the tasks run.

The cluster tests start a real ``dask scheduler`` and ``dask worker``
processes on 127.0.0.1 and compare what the sweep stores, row for row, with
the same tasks run one after another in this process.  press2, 20 s runs.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from regctl.cli import main
from regctl.sweep.execute import execute, plan, rows_of, run_serially
from regctl.sweep.spec import SweepFileError, draw_samples, load_sweep
from regctl.sweep.tasks import Task, run_task

ROOT = Path(__file__).resolve().parents[1]
DASK = Path(sys.executable).parent / "dask"

SWEEP = """\
name = "tiny"
plant = "press2"
designs = ["open-loop", "lqr"]
scenarios = ["tension-step"]
speeds = ["nominal"]
seeds = [3]
samples = {samples}
sampler = "{sampler}"
sampler_seed = {seed}
tolerance = 25e-6
duration = 20.0
warmup = 0.0

[uncertainty."web.modulus"]
distribution = "normal"
sd = 0.15

[uncertainty."units.nip_force"]
distribution = "uniform"
half_width = 0.2
per_unit = true

[uncertainty."effects.web_slip.viscous_friction"]
distribution = "lognormal"
sigma = 0.3
"""


def write_sweep(folder: Path, samples: int = 4, sampler: str = "lhs", seed: int = 1,
                extra: str = "", name: str = "sweep.toml") -> Path:
    p = folder / name
    p.write_text(SWEEP.format(samples=samples, sampler=sampler, seed=seed) + extra)
    return p


def _env() -> dict:
    env = dict(os.environ)
    env.update(PYTHONPATH=str(ROOT), OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1",
               MPLBACKEND="Agg")
    return env


def _key(v):
    return "nan" if isinstance(v, float) and math.isnan(v) else v


def _normal(rows: list[dict]) -> list[dict]:
    return [{k: _key(v) for k, v in r.items()} for r in rows]


def parquet_rows(out: Path) -> list[dict]:
    import pyarrow.parquet as pq

    return _normal(pq.read_table(out / "runs.parquet").to_pylist())


def reference(path: Path) -> list[dict]:
    """The sweep's rows with every task run serially in this process."""
    spec = load_sweep(path)
    samples = draw_samples(spec)
    from regctl.sweep.execute import design_nominal

    planned = plan(spec, samples, design_nominal(spec))
    return _normal(rows_of(planned, samples, run_serially(planned)))


# ----------------------------------------------------------------- sampling
def test_sampling_is_deterministic_for_a_seed(tmp_path):
    for sampler in ("lhs", "sobol"):
        a = draw_samples(load_sweep(write_sweep(tmp_path, 16, sampler, 7)))
        b = draw_samples(load_sweep(write_sweep(tmp_path, 16, sampler, 7)))
        c = draw_samples(load_sweep(write_sweep(tmp_path, 16, sampler, 8)))
        assert [s.values for s in a] == [s.values for s in b]
        assert [s.plant.fingerprint() for s in a] == [s.plant.fingerprint() for s in b]
        assert [s.values for s in a] != [s.values for s in c]
    # the values drawn are the plant's: the sampled press carries them
    s = a[3]
    assert s.plant.web.modulus == s.values["web.modulus"]
    assert s.plant.unit(2).nip_force == s.values["units.nip_force[2]"]
    assert s.plant.unit(1).nip_force != s.plant.unit(2).nip_force  # per unit: independent
    wv = s.plant.effect("web_slip").params.viscous_friction
    assert wv == s.values["effects.web_slip.viscous_friction"]


def test_latin_hypercube_puts_one_sample_in_each_stratum(tmp_path):
    n = 20
    samples = draw_samples(load_sweep(write_sweep(tmp_path, n)))
    nominal = 8000.0  # press2 nip force; uniform +-20 %
    for col in ("units.nip_force[1]", "units.nip_force[2]"):
        u = [(s.values[col] - 0.8 * nominal) / (0.4 * nominal) for s in samples]
        assert sorted(int(math.floor(n * x)) for x in u) == list(range(n))


def _phi(x: float) -> float:
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


def test_draws_are_truncated_to_the_bounds_and_physical_range(tmp_path):
    # a normal of 50 % sd cut to [0.9, 1.05] x nominal by min/max: a truncated
    # normal, checked against its CDF written here with math.erf
    nom = 1.5e9
    extra = f"""
[uncertainty."line.infeed_tension"]
distribution = "normal"
sd = 0.5
min = {0.9 * 600.0}
max = {1.05 * 600.0}
"""
    n = 200
    samples = draw_samples(load_sweep(write_sweep(tmp_path, n, extra=extra)))
    x = np.sort([s.values["line.infeed_tension"] for s in samples])
    assert x.min() >= 540.0 and x.max() <= 630.0
    mu, sd = 600.0, 300.0
    fa, fb = _phi((540.0 - mu) / sd), _phi((630.0 - mu) / sd)
    cdf = np.array([(_phi((v - mu) / sd) - fa) / (fb - fa) for v in x])
    assert np.max(np.abs(cdf - (np.arange(n) + 0.5) / n)) < 1.0 / n  # LHS: one per stratum
    # the physical range alone: a modulus (> 0) with a 300 % sd stays positive, and
    # so does a nip force (>= 0) with 200 %; untruncated, a third would be negative
    extra = """
[uncertainty."units.station_damping"]
distribution = "normal"
sd = 2.0
scale = "relative"
"""
    text = write_sweep(tmp_path, n, extra=extra).read_text().replace("sd = 0.15", "sd = 3.0")
    (tmp_path / "wide.toml").write_text(text)
    samples = draw_samples(load_sweep(tmp_path / "wide.toml"))
    e = np.array([s.values["web.modulus"] for s in samples])
    d = np.array([s.values["units.station_damping"] for s in samples])
    assert e.min() > 0 and d.min() >= 0
    # a normal truncated at 0 (its CDF by math.erf), not one clipped there
    for x, mu, sd in ((e, nom, 3.0 * nom), (d, 0.2, 0.4)):
        f0 = _phi(-mu / sd)
        cdf = np.array([(_phi((v - mu) / sd) - f0) / (1 - f0) for v in np.sort(x)])
        assert np.max(np.abs(cdf - (np.arange(n) + 0.5) / n)) < 1.0 / n
    for s in samples:
        assert s.plant.web.modulus > 0 and all(u.station_damping >= 0 for u in s.plant.units)


# --------------------------------------------------------------- validation
@pytest.mark.parametrize("edit, words", [
    (('"web.modulus"', '"web.modulu"'),
     ["uncertainty.web.modulu", "no plant parameter named 'web.modulu'",
      "did you mean 'web.modulus'", "expected a real-valued parameter"]),
    (('"units.nip_force"', '"units.nip_forces"'),
     ["uncertainty.units.nip_forces", "did you mean 'units.nip_force'"]),
    (('distribution = "normal"', 'distribution = "gaussian"'),
     ["uncertainty.web.modulus.distribution", "'gaussian'", "expected one of 'normal'"]),
    (('sd = 0.15', 'half_width = 0.15'),
     ["unknown key 'uncertainty.web.modulus.half_width'", "expected one of distribution, sd"]),
    (('sd = 0.15', 'sd = -0.1'), ["uncertainty.web.modulus.sd", "expected a number > 0"]),
    (('samples = 4', 'sampels = 4'), ["unknown key 'sampels'", "did you mean 'samples'"]),
    (('sampler = "lhs"', 'sampler = "halton"'), ["key 'sampler' = 'halton'", "'sobol'"]),
    (('scenarios = ["tension-step"]', 'scenarios = ["tension-stp"]'),
     ["scenarios[0]", "did you mean 'tension-step'"]),
    (('"open-loop", "lqr"', '"open-loop", "lqq"'), ["designs[1]", "did you mean 'lqr'"]),
])
def test_bad_sweep_files_are_clear_errors(tmp_path, capsys, edit, words):
    p = write_sweep(tmp_path)
    text = p.read_text()
    assert edit[0] in text
    p.write_text(text.replace(edit[0], edit[1], 1))
    with pytest.raises(SweepFileError) as err:
        load_sweep(p)
    msg = str(err.value)
    assert msg.startswith(str(p))
    for w in words:
        assert w in msg, msg
    # the command says it in one line, no traceback, and computes nothing
    assert main(["sweep", str(p), "--out", str(tmp_path / "out")]) == 1
    cap = capsys.readouterr()
    assert cap.err.startswith("regctl sweep: error: ") and "Traceback" not in cap.err
    assert not (tmp_path / "out" / "tasks").exists()


def test_a_failed_controller_is_a_result_row():
    from regctl.plant import load_plant

    plant = load_plant("press2")
    res = run_task(Task("broken", "steady", 1.0, 0, plant, doc={"n_units": 5,
                                                                "strategy": "pid"}))
    assert [r["unit"] for r in res["rows"]] == [2]
    r = res["rows"][0]
    assert r["status"].startswith("failed: GainsFileError") and not r["diverged"]
    assert math.isnan(r["peak_error"])


# ------------------------------------------------------------------ cluster
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_worker(address: str, name: str) -> subprocess.Popen:
    return subprocess.Popen(
        [str(DASK), "worker", address, "--nthreads", "1", "--nworkers", "1", "--name", name,
         "--no-dashboard", "--host", "127.0.0.1"], env=_env(), start_new_session=True,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)


@pytest.fixture(scope="module")
def cluster():
    """A ``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1."""
    from distributed import Client

    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    sched = subprocess.Popen(
        [str(DASK), "scheduler", "--host", "127.0.0.1", "--port", str(port),
         "--no-dashboard"], env=_env(), start_new_session=True,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers = []
    try:
        workers = [_start_worker(address, f"w{i}") for i in (1, 2)]
        with Client(address, timeout="60s") as c:
            c.wait_for_workers(2, timeout=60)
        yield address
    finally:
        for w in workers:
            _stop(w)
        _stop(sched)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A sweep of 4 samples x 2 strategies and its serially computed rows."""
    folder = tmp_path_factory.mktemp("small")
    p = write_sweep(folder, 4)
    return p, reference(p)


@pytest.fixture(scope="module")
def larger(tmp_path_factory):
    """8 samples x 2 strategies (16 tasks) and its serial rows."""
    folder = tmp_path_factory.mktemp("larger")
    p = write_sweep(folder, 8, seed=5)
    return p, reference(p)


def test_scheduler_local_cluster_and_serial_give_the_same_rows(cluster, small, tmp_path):
    path, ref = small
    assert len(ref) == 4 * 2 and {r["status"] for r in ref} == {"ok"}
    assert main(["sweep", str(path), "--out", str(tmp_path / "remote"), "--scheduler",
                 cluster, "--quiet"]) == 0
    assert parquet_rows(tmp_path / "remote") == ref
    # the compiled simulator: one per worker process (press2's structure, one step
    # count for these samples), reused by every task the worker ran
    import json

    from distributed import Client

    ran: dict[int, int] = {}
    for f in (tmp_path / "remote" / "tasks").glob("*.json"):
        pid = json.loads(f.read_text())["worker"]
        ran[pid] = ran.get(pid, 0) + 1
    with Client(cluster, timeout="60s") as c:
        compiled = dict(c.run(lambda: (os.getpid(), len(
            __import__("regctl.simulate", fromlist=["_COMPILED"])._COMPILED))).values())
    assert sum(ran.values()) == 8 and set(ran) <= set(compiled)
    assert all(compiled[pid] == 1 for pid in ran), (ran, compiled)
    assert main(["sweep", str(path), "--out", str(tmp_path / "local"), "--workers", "2",
                 "--quiet"]) == 0
    assert parquet_rows(tmp_path / "local") == ref
    doc = json.loads((tmp_path / "remote" / "summary.json").read_text())
    g = doc["summary"]["lqr"]["tension-step"]
    peaks = [r["peak_error"] for r in ref if r["strategy"] == "lqr"]
    inside = sum(p <= 25e-6 for p in peaks)
    assert g["within_tolerance"]["k"] == inside and g["within_tolerance"]["n"] == 4
    assert math.isclose(g["peak_error_m"]["q50"], float(np.median(peaks)))
    assert {s["parameter"] for s in g["sensitivity"]} == {
        "web.modulus", "units.nip_force[1]", "units.nip_force[2]",
        "effects.web_slip.viscous_friction"}
    assert (tmp_path / "remote" / "index.html").read_text().count("<img") == 3


def test_a_worker_killed_mid_sweep_changes_nothing(cluster, larger, tmp_path):
    from distributed import Client

    path, ref = larger
    victim = _start_worker(cluster, "victim")
    killed = threading.Event()
    try:
        with Client(cluster, timeout="60s") as c:
            c.wait_for_workers(3, timeout=60)
            addr = next(a for a, w in c.scheduler_info(n_workers=-1)["workers"].items()
                        if w["name"] == "victim")
            spec = load_sweep(path)
            samples = draw_samples(spec)
            from regctl.sweep.execute import design_nominal

            planned = plan(spec, samples, design_nominal(spec))
            out = tmp_path / "out"
            box = {}

            def sweep():
                box["stats"] = execute(planned, out, scheduler=cluster, progress=False)

            th = threading.Thread(target=sweep)
            th.start()
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and th.is_alive():
                stacks = c.call_stack()
                if any(str(k).startswith("regctl-sweep-") for k in stacks.get(addr, {})):
                    os.killpg(victim.pid, signal.SIGKILL)  # in the middle of a task
                    killed.set()
                    break
                time.sleep(0.02)
            th.join(120)
        assert killed.is_set(), "the victim never ran a task"
        stats = box["stats"]
        assert stats.computed == stats.tasks == 16  # each task stored once
        stored = {p.stem for p in (out / "tasks").glob("*.json")}
        assert stored == {p.key for p in planned}
        results = {k: __import__("json").loads((out / "tasks" / f"{k}.json").read_text())
                   for k in stored}
        assert _normal(rows_of(planned, samples, results)) == ref
    finally:
        _stop(victim)


def test_an_interrupted_sweep_computes_only_the_missing_tasks(cluster, larger, tmp_path):
    import json

    path, ref = larger
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "regctl.cli", "sweep", str(path), "--out",
                             str(out), "--scheduler", cluster, "--quiet"], env=_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and proc.poll() is None:
        if len(list((out / "tasks").glob("*.json"))) >= 3:
            break
        time.sleep(0.02)
    proc.kill()
    proc.wait(10)
    before = {p.stem for p in (out / "tasks").glob("*.json")}
    assert 3 <= len(before) < 16, len(before)
    assert not list((out / "tasks").glob(".*.tmp"))  # nothing half-written left
    assert not (out / "runs.parquet").exists()
    mtimes = {k: (out / "tasks" / f"{k}.json").stat().st_mtime_ns for k in before}
    assert main(["sweep", str(path), "--out", str(out), "--scheduler", cluster,
                 "--quiet"]) == 0
    run = json.loads((out / "summary.json").read_text())["this_run"]
    assert run["stored_before"] == len(before)
    assert run["computed"] == 16 - len(before)
    assert {k: (out / "tasks" / f"{k}.json").stat().st_mtime_ns for k in before} == mtimes
    assert parquet_rows(out) == ref
    # a third run computes nothing and writes the same table
    assert main(["sweep", str(path), "--out", str(out), "--scheduler", cluster,
                 "--quiet"]) == 0
    assert json.loads((out / "summary.json").read_text())["this_run"]["computed"] == 0
    assert parquet_rows(out) == ref


def test_redesign_designs_on_each_sample(tmp_path):
    from regctl.sweep.execute import design_nominal

    text = write_sweep(tmp_path, 2).read_text().replace('"open-loop", "lqr"', '"lqr"')
    once = tmp_path / "once.toml"
    once.write_text(text)
    redo = tmp_path / "redo.toml"
    redo.write_text(text.replace("samples = 2", "samples = 2\nredesign = true"))
    a, b = load_sweep(once), load_sweep(redo)
    sa, sb = draw_samples(a), draw_samples(b)
    assert [s.values for s in sa] == [s.values for s in sb]
    pa = plan(a, sa, design_nominal(a))
    pb = plan(b, sb, design_nominal(b))
    assert all(p.task.doc is not None and p.task.design is None for p in pa)
    assert all(p.task.doc is None and p.task.design is not None for p in pb)
    assert {p.key for p in pa}.isdisjoint({p.key for p in pb})
    ra, rb = run_task(pa[0].task), run_task(pb[0].task)
    assert ra["rows"][0]["status"] == rb["rows"][0]["status"] == "ok"
    # gains made on the sampled press, not the nominal one: another loop
    assert ra["rows"][0]["travel"] != rb["rows"][0]["travel"]


def test_the_example_sweep_file_is_valid():
    spec = load_sweep(ROOT / "sweeps" / "press8_default.toml")
    assert spec.plant.name == "press8" and spec.samples >= 100
    assert [d.name for d in spec.designs] == ["open-loop", "pid", "smith", "lqr", "mpc_plan",
                                              "lqr-mv"]
    assert set(spec.scenarios) == {"steady", "tension-step"}
    samples = draw_samples(spec)
    assert len(samples) == spec.samples
    assert len({s.plant.fingerprint() for s in samples}) == spec.samples


def test_summary_figures_against_hand_computed_ones():
    from regctl.sweep.results import group_summary, wilson

    z2 = 1.959963984540054 ** 2
    assert math.isclose(wilson(0, 2)["high"], z2 / (2 + z2)) and wilson(0, 2)["low"] == 0
    assert math.isclose(wilson(5, 5)["low"], 5 / (5 + z2)) and wilson(5, 5)["high"] == 1
    # 40 runs of 2 colours; the peak rises with a and falls with b's square: a leads
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0, 1, 40), rng.uniform(-1, 1, 40)
    rows = []
    for i in range(40):
        for k in (2, 3):
            peak = 1e-5 * (1 + a[i]) + 2e-6 * (1 - b[i] ** 2) + (1e-7 if k == 3 else 0.0)
            rows.append({"sample": i, "task": f"t{i}", "unit": k, "speed": 1.0, "seed": 0,
                         "a": a[i], "b": b[i], "peak_error": peak, "rms_error": peak / 2,
                         "status": "ok", "diverged": False})
    rows[-1] = {**rows[-1], "status": "diverged", "diverged": True,
                "peak_error": float("nan"), "rms_error": float("nan")}
    g = group_summary(rows, ["a", "b"], tolerance=1.6e-5)
    run_peak = [max(rows[2 * i]["peak_error"], rows[2 * i + 1]["peak_error"])
                for i in range(39)] + [math.inf]
    inside = sum(p <= 1.6e-5 for p in run_peak)
    assert g["within_tolerance"]["k"] == inside and g["within_tolerance"]["n"] == 40
    assert g["diverged_runs"] == 1 and g["worst_1_percent"]["worst"][0]["sample"] == 39

    def ranks(x):
        r = np.empty(len(x))
        r[np.argsort(x, kind="stable")] = np.arange(len(x))
        return r

    rho_a = float(np.corrcoef(ranks(a), ranks(np.array(run_peak)))[0, 1])
    assert [s["parameter"] for s in g["sensitivity"]] == ["a", "b"]
    assert math.isclose(g["sensitivity"][0]["spearman_rho"], rho_a, rel_tol=1e-9)
    finite = np.sort([r["peak_error"] for r in rows if r["status"] == "ok"])
    assert math.isclose(g["peak_error_m"]["q50"], float(np.median(finite)))

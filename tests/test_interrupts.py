"""Concurrent writers and stop signals never lose or mismatch the user's files.

Two processes writing the same output at once leave the CSV and the sidecar
JSON of one and the same run; SIGTERM, SIGHUP or Ctrl-C during a write leave
no temporary file and the earlier output as it was; an interrupted
``report --workers 2`` says "interrupted" in one line.  Everything here runs
real processes (the point is what the operating system does to them).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from conftest import REPO

PY = sys.executable
ENV = {**os.environ, "PYTHONPATH": str(REPO), "MPLBACKEND": "Agg",
       "OPENBLAS_NUM_THREADS": "1"}
ENV.pop("REGCTL_DEBUG", None)


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _pair_is_one_run(csv: Path) -> dict:
    """The sidecar of ``csv``, after checking (with hashlib, not regctl) that
    it records the sha256 of exactly this CSV."""
    side = json.loads(csv.with_suffix(".json").read_text())
    assert side["files"] == {csv.name: _sha(csv)}, (
        f"the sidecar {csv.with_suffix('.json')} belongs to another CSV than {csv}")
    return side


def _hidden(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


# ------------------------------------------------------------ concurrent writers
#: A writer of one CSV + sidecar pair whose renames are slowed down (each
#: ``os.replace`` is followed by a pause), so that two of them interleave
#: unless regctl serialises the pair.
_SLOW_WRITER = textwrap.dedent("""
    import os, sys, time
    from pathlib import Path
    from regctl.fileio import atomic_write_many
    name, start, pause, out = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
    real = os.replace
    def slow(a, b):
        real(a, b)
        time.sleep(pause)
    os.replace = slow
    while time.time() < start:
        time.sleep(0.001)
    out = Path(out)
    atomic_write_many({out: lambda f: f.write(f"writer\\n{name}\\n" * 1000)},
                      manifest=out.with_suffix(".json"),
                      meta={"regctl_version": "test", "writer": name})
""")


@pytest.mark.parametrize("first", ["A", "B"])
def test_two_writers_of_one_pair_never_mix_their_files(tmp_path, first):
    """The first writer pauses 0.4 s after each rename, the second starts
    0.15 s later without pausing: unserialised, the CSV would be the second's
    and the sidecar the first's."""
    out = tmp_path / "same.csv"
    start = time.time() + 1.0
    second = "B" if first == "A" else "A"
    procs = [subprocess.Popen([PY, "-c", _SLOW_WRITER, first, str(start), "0.4", str(out)],
                              env=ENV),
             subprocess.Popen([PY, "-c", _SLOW_WRITER, second, str(start + 0.15), "0", str(out)],
                              env=ENV)]
    assert [p.wait(timeout=60) for p in procs] == [0, 0]
    side = _pair_is_one_run(out)
    assert out.read_text().splitlines()[1] == side["writer"]
    assert _hidden(tmp_path) == [], "a temporary or lock file was left behind"


def test_concurrent_simulate_runs_leave_a_matching_csv_and_sidecar(tmp_path):
    """Two ``regctl simulate --out same.csv`` with different seeds, started
    together, 4 times: the CSV and the sidecar are always of one run (its
    seed's CSV, byte for byte)."""
    ref = {}
    for seed in (1, 2):  # what each seed's run writes on its own
        p = tmp_path / f"ref{seed}.csv"
        subprocess.run([PY, "-m", "regctl.cli", "simulate", "press2", "--duration", "4",
                        "--seed", str(seed), "--scenario", "tension-noise", "--out", str(p)],
                       env=ENV, check=True, capture_output=True)
        ref[seed] = _sha(p)
    assert ref[1] != ref[2]
    out = tmp_path / "same.csv"
    for _ in range(4):
        procs = [subprocess.Popen([PY, "-m", "regctl.cli", "simulate", "press2", "--duration",
                                   "4", "--seed", str(seed), "--scenario", "tension-noise",
                                   "--out", str(out)], env=ENV, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.PIPE, text=True)
                 for seed in (1, 2)]
        for p in procs:
            assert p.wait(timeout=120) == 0, p.stderr.read()
            p.stderr.close()
        side = _pair_is_one_run(out)
        assert ref[side["seed"]] == _sha(out)
        assert _hidden(tmp_path) == []


# ------------------------------------------------------------------ stop signals
def _simulate_cmd(out: Path) -> list[str]:
    # 60 s at 0.5 ms: an 18 MB CSV, long enough to be caught mid-write
    return [PY, "-m", "regctl.cli", "simulate", "press2", "--duration", "60",
            "--output-dt", "0.0005", "--out", str(out)]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT])
def test_a_stop_signal_mid_write_leaves_no_temporary_and_the_old_output(tmp_path, sig):
    out = tmp_path / "run.csv"
    subprocess.run([PY, "-m", "regctl.cli", "simulate", "press2", "--duration", "2",
                    "--out", str(out)], env=ENV, check=True, capture_output=True)
    before = {p.name: p.read_bytes() for p in (out, out.with_suffix(".json"))}
    proc = subprocess.Popen(_simulate_cmd(out), env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not any(n.endswith(".tmp") for n in _hidden(tmp_path)):
        assert proc.poll() is None, "the run ended before it was caught writing"
        assert time.monotonic() < deadline
        time.sleep(0.001)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + sig, err
    assert "Traceback" not in err and err.count("\n") == 1, err
    assert f"interrupted ({signal.Signals(sig).name})" in err, err
    assert _hidden(tmp_path) == [], "a temporary or lock file was left behind"
    assert {p.name: p.read_bytes() for p in (out, out.with_suffix(".json"))} == before


def _children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(c) for c in path.read_text().split()] if path.exists() else []


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs /proc")
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupted_report_with_two_workers_says_interrupted(tmp_path, sig):
    """The signal goes to the whole process group, as a terminal's Ctrl-C or
    a process manager's stop does, once the pool's processes are starting."""
    out = tmp_path / "rep"
    proc = subprocess.Popen([PY, "-m", "regctl.cli", "report", "press2", "--designs",
                             str(REPO / "designs" / "pid.toml"), "--workers", "2",
                             "--out", str(out)], env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 60
    while len(_children(proc.pid)) < 2:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the workers did not start"
        time.sleep(0.01)
    time.sleep(0.3)  # the workers are still importing regctl: the worst moment
    os.killpg(proc.pid, sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode != 0
    assert "Traceback" not in err, err
    assert err.strip().splitlines() == [
        f"regctl report: interrupted ({signal.Signals(sig).name}); nothing half-written "
        "was left"], err
    assert not out.exists() and _hidden(tmp_path) == []


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs /proc")
@pytest.mark.parametrize("delay", [0.0, 0.05, 0.2])
def test_a_ctrl_c_while_casadi_calls_back_still_stops_the_report(tmp_path, delay):
    """Ctrl-C within a fraction of a second of the first child process often
    lands while CasADi is calling back into Python (building the model, the
    trim), which drops the KeyboardInterrupt; the report ran to the end and
    exited 0 (seen at 0.05 and 0.2 s).  The recorded signal is raised again
    at the next step, and nothing is published."""
    out = tmp_path / "rep"
    proc = subprocess.Popen([PY, "-m", "regctl.cli", "report", "press2", "--designs",
                             str(REPO / "designs" / "pid.toml"), "--workers", "2",
                             "--out", str(out)], env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 60
    while not _children(proc.pid):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "no child process started"
        time.sleep(0.002)
    time.sleep(delay)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1:] == [
        "regctl report: interrupted (SIGINT); nothing half-written was left"], err
    assert not out.exists() and _hidden(tmp_path) == []


def test_a_swallowed_stop_signal_writes_nothing(tmp_path):
    """A KeyboardInterrupt that some library drops does not let a later write
    through: the handlers record the signal and the writer raises it again."""
    script = textwrap.dedent(f"""
        import os, signal, sys
        from regctl.fileio import atomic_write_text, install_signal_handlers
        install_signal_handlers()
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(1000):
                pass
        except KeyboardInterrupt:
            pass  # what CasADi does with an exception raised in its callbacks
        try:
            atomic_write_text({str(tmp_path / 'out.txt')!r}, "late")
        except KeyboardInterrupt as err:
            print(type(err).__name__, err.args)
            sys.exit(0)
        sys.exit(1)
    """)
    res = subprocess.run([PY, "-c", script], env=ENV, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("Interrupted"), res.stdout
    assert not (tmp_path / "out.txt").exists() and _hidden(tmp_path) == []


def test_nohup_keeps_sighup_ignored(tmp_path):
    """A run started under nohup (SIGHUP ignored) is not stopped by a hangup."""
    out = tmp_path / "run.csv"
    script = textwrap.dedent(f"""
        import os, signal, sys
        signal.signal(signal.SIGHUP, signal.SIG_IGN)  # what nohup does before exec
        from regctl.cli import main
        from regctl.fileio import install_signal_handlers
        install_signal_handlers()
        os.kill(os.getpid(), signal.SIGHUP)
        sys.exit(main(["simulate", "press2", "--duration", "1", "--out", {str(out)!r}]))
    """)
    res = subprocess.run([PY, "-c", script], env=ENV, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert out.exists()

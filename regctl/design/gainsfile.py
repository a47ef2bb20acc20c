"""A gains file checked in full before it drives a press (issue 22).

A gains file is what a drive or PLC executes, so it is read like the plant
file: every key the run-time controller uses is checked for its type, its
finiteness, its shape, and where physics fixes it, its sign and magnitude;
and the file must have been designed on the plant it is run on.  Every
error names the file, the key (its path inside the JSON, e.g.
``schedule[0].loops.2.kp``), what was expected and what was found.

What is checked (:func:`check_gains`):

* the format tag (``regctl-gains-1``; :func:`regctl.fileio.read_json_document`),
  the strategy, the plant name, ``n_units``, ``speeds_m_per_s``, a non-empty
  ``schedule`` and ``provenance.plant_fingerprint``;
* the speed grid: finite, strictly increasing, equal to ``speeds_m_per_s``
  and inside the plant's ``[line] min_speed .. max_speed``;
* per-unit designs (pid, smith): one loop per colour 2..N, with ``kp``,
  ``ki``, ``kd`` finite numbers of the sign of the compensator -> register
  channel (:data:`regctl.registration.COMPENSATOR_CHANNEL_SIGN`: a flipped
  sign is positive feedback; ``ki`` must not be zero) and of plausible
  magnitude (:data:`LOOP_GAIN_MAX`); the Smith predictor's internal model;
* coupled designs (lqr, mpc): every matrix finite and of the shape the
  others give it, the dimensions those of the plant, the MPC's weights;
* the plant: ``n_units`` must match (nothing else can run); the plant name
  and fingerprint (:meth:`regctl.plant.Plant.fingerprint`) must match unless
  ``allow_other_plant``, in which case the difference is returned, to be said
  on stderr and recorded in every output (:meth:`GainsFile.record`).
"""

from __future__ import annotations

import difflib
import hashlib
import math
import numbers
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import GainsFileError
from ..plant import Plant
from ..registration import COMPENSATOR_CHANNEL_SIGN
from ..validated import show

#: Largest plausible per-repeat loop gain of a per-unit design: |kp|,
#: |ki| Ts and |kd| / Ts [m of command per m of error].  The channel's static
#: gain is 1 m/m (a lasting move dl shifts the register by -dl) and the
#: tuner searches |kp| <= 2 / |P(0)| = 2 (regctl.design.pid.tune_pid); a loop
#: gain of 10 per print repeat on a delayed unit-gain plant is unstable, so a
#: larger value is a typing or unit mistake, never a design.
LOOP_GAIN_MAX = 10.0

#: Keys every gains file has at the top level (and what they are).
_TOP = {"strategy": "a string naming the strategy ('pid', 'smith', 'pid_resonant', 'lqr' "
                    "or 'mpc')",
        "plant": "a string: the name of the plant the gains were designed on",
        "n_units": "an integer: the number of print units of that plant",
        "speeds_m_per_s": "an array of the grid speeds [m/s]",
        "schedule": "a non-empty array of objects, one per grid speed",
        "provenance": "an object with the plant's fingerprint (plant_fingerprint)"}


def json_type(value: Any) -> str:
    """The JSON name of a value's type, for 'found ...' messages."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, numbers.Integral):
        return "an integer" if _is_number(value) else "an integer too large for any float"
    if isinstance(value, numbers.Real):
        return "a number" if _is_number(value) else f"a non-finite number ({value})"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "an array"
    if isinstance(value, dict):
        return "an object"
    return f"a {type(value).__name__}"


def _is_number(v: Any) -> bool:
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:  # a JSON integer beyond any float
        return False


@dataclass(frozen=True)
class GainsFile:
    """A gains file that passed :func:`check_gains`.

    Attributes
    ----------
    path : str
        The file as given.
    sha256 : str
        Hash of its bytes (hex).
    doc : dict
        The document (``"inf"``/``"nan"`` strings read as floats).
    other_plant : str
        Empty, or what differs between the plant the gains were designed on
        and the one they are run on (accepted with ``allow_other_plant``).
    """

    path: str
    sha256: str
    doc: dict
    other_plant: str = ""

    def record(self, plant: Plant) -> dict:
        """What an output that used this file records about it."""
        prov = self.doc.get("provenance", {})
        return {"path": self.path, "sha256": self.sha256,
                "strategy": self.doc.get("strategy"), "design": self.doc.get("design"),
                "designed_for_plant": self.doc.get("plant"),
                "designed_for_fingerprint": prov.get("plant_fingerprint"),
                "run_on_plant": plant.name, "run_on_fingerprint": plant.fingerprint(),
                "other_plant": bool(self.other_plant),
                **({"other_plant_note": self.other_plant} if self.other_plant else {})}


class _Reader:
    """Checks of one gains file; every failure names the file and the key."""

    def __init__(self, file: str):
        self.file = file

    def fail(self, key: str, value: Any, expected: str, found: str | None = None
             ) -> GainsFileError:
        found = f"found {json_type(value)}" if found is None else found
        return GainsFileError(f"{self.file}: key '{key}' = {show(value)}: expected {expected}"
                              + (f", {found}" if found else ""))

    def missing(self, key: str, expected: str, present: list[str]) -> GainsFileError:
        name = key.rsplit(".", 1)[-1]
        close = difflib.get_close_matches(name, present, n=1, cutoff=0.5)
        hint = f" (found {close[0]!r}: renamed?)" if close else ""
        return GainsFileError(f"{self.file}: missing key '{key}'{hint}: expected {expected}; "
                              "re-run `regctl design` to write a complete gains file")

    def get(self, d: dict, key: str, where: str, expected: str) -> Any:
        path = f"{where}.{key}" if where else key
        if key not in d:
            raise self.missing(path, expected, [str(k) for k in d])
        return d[key]

    def table(self, value: Any, key: str, expected: str = "an object") -> dict:
        if not isinstance(value, dict):
            raise self.fail(key, value, expected)
        return value

    def number(self, value: Any, key: str, expected: str = "a finite number") -> float:
        if not _is_number(value):
            raise self.fail(key, value, expected)
        return float(value)

    def integer(self, value: Any, key: str, lo: int = 0) -> int:
        if (isinstance(value, bool) or not isinstance(value, numbers.Integral)
                or value < lo):
            raise self.fail(key, value, f"an integer >= {lo}",
                            None if not isinstance(value, numbers.Integral)
                            or isinstance(value, bool) else "")
        return int(value)

    def array(self, value: Any, key: str, shape: tuple[int | None, ...],
              integer: bool = False) -> tuple[int, ...]:
        """Check a nested array of finite numbers (integers) of ``shape``
        (``None``: any length, the same in every row); returns its shape."""
        noun = "integers" if integer else "finite numbers"
        dims = "x".join("n" if s is None else str(s) for s in shape)
        expected = f"a {dims} array of {noun}" if len(shape) > 1 else \
            (f"an array of {shape[0]} {noun}" if shape[0] is not None else f"an array of {noun}")
        got: list[int] = []

        def walk(v: Any, k: str, depth: int) -> None:
            if depth == len(shape):
                ok = (isinstance(v, numbers.Integral) and not isinstance(v, bool)) if integer \
                    else _is_number(v)
                if not ok:
                    raise self.fail(k, v, f"{'an integer' if integer else 'a finite number'} "
                                          f"(an element of {key}: {expected})")
                return
            if not isinstance(v, list):
                raise self.fail(k, v, expected)
            if len(got) <= depth:
                got.append(len(v))
            want = shape[depth] if shape[depth] is not None else got[depth]
            if len(v) != want:
                raise self.fail(k, show_len(v), expected, f"found {len(v)} entries")
            for i, x in enumerate(v):
                walk(x, f"{k}[{i}]", depth + 1)

        walk(value, key, 0)
        return tuple(got) + (0,) * (len(shape) - len(got))


def show_len(v: list) -> str:
    return f"[... {len(v)} entries]"


def sha256_of(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def read_gains(path: str | Path, plant: Plant, *, allow_other_plant: bool = False
               ) -> GainsFile:
    """Read and check a gains file for ``plant`` (see the module docstring).

    Raises
    ------
    GainsFileError
        Anything wrong, naming the file, the key, the expectation and what
        was found; a file designed on another plant unless ``allow_other_plant``.
    """
    from .engine import load_gains

    doc = load_gains(path)
    other = check_gains(doc, plant, str(path), allow_other_plant=allow_other_plant)
    return GainsFile(str(path), sha256_of(path), doc, other)


def check_gains(doc: dict, plant: Plant, source: str, *, allow_other_plant: bool = False
                ) -> str:
    """Check a gains document against ``plant``; returns what differs
    between the plant it was designed on and ``plant`` (empty: the same),
    which is an error unless ``allow_other_plant``."""
    from .engine import REGISTRY

    r = _Reader(source)
    top = {k: r.get(doc, k, "", v) for k, v in _TOP.items()}
    strategy = top["strategy"]
    if not isinstance(strategy, str) or strategy not in REGISTRY:
        raise r.fail("strategy", strategy, "one of " + ", ".join(map(repr, REGISTRY)),
                     None if not isinstance(strategy, str) else "")
    if not isinstance(top["plant"], str):
        raise r.fail("plant", top["plant"], _TOP["plant"])
    n = r.integer(top["n_units"], "n_units", lo=2)
    if n != plant.n_units:
        raise GainsFileError(f"{source}: designed for {n} units, plant {plant.name} has "
                             f"{plant.n_units}: a gains file runs only on a press with its "
                             "number of units")
    prov = r.table(top["provenance"], "provenance", _TOP["provenance"])
    fp = r.get(prov, "plant_fingerprint", "provenance",
               "the 16-hex-digit fingerprint of the plant the gains were designed on")
    if not isinstance(fp, str):
        raise r.fail("provenance.plant_fingerprint", fp, "a string of 16 hex digits")
    _check_speeds(r, top["speeds_m_per_s"], top["schedule"], plant)
    sch = top["schedule"]
    for i, entry in enumerate(sch):
        where = f"schedule[{i}]"
        ts = r.number(r.get(entry, "sample_time_s", where, "the print repeat [s]"),
                      f"{where}.sample_time_s", "a finite number > 0 [s] (the print repeat)")
        if not ts > 0:
            raise r.fail(f"{where}.sample_time_s", ts, "a number > 0 [s] (the print repeat)",
                         "")
        if strategy in ("pid", "smith", "pid_resonant"):
            _check_loops(r, entry, where, plant, ts, smith=strategy == "smith",
                         resonant=strategy == "pid_resonant")
        else:
            _check_coupled(r, entry, where, plant, mpc=strategy == "mpc")
    if strategy == "mpc":
        _check_mpc_weights(r, doc)
    if doc.get("crank_ff") is not None:
        _check_crank_ff(r, doc["crank_ff"], plant, [e["speed"] for e in sch])
    if doc.get("decoupling") is not None:
        _check_decoupling(r, doc["decoupling"], plant, [e["speed"] for e in sch])
    return _plant_difference(r, doc["plant"], fp, plant, allow_other_plant)


def _check_speeds(r: _Reader, speeds: Any, sch: Any, plant: Plant) -> None:
    if not isinstance(sch, list) or not sch:
        raise r.fail("schedule", sch, _TOP["schedule"],
                     None if not isinstance(sch, list) else "found an empty array")
    r.array(speeds, "speeds_m_per_s", (len(sch),))
    lo, hi = plant.line.min_speed, plant.line.max_speed
    prev = -math.inf
    for i, entry in enumerate(sch):
        where = f"schedule[{i}]"
        entry = r.table(entry, where, "an object (one grid speed's design)")
        v = r.number(r.get(entry, "speed", where, "the grid speed [m/s]"), f"{where}.speed",
                     "a finite number [m/s]")
        if not lo <= v <= hi * (1 + 1e-12):
            raise r.fail(f"{where}.speed", v, f"a speed in the plant's operating range "
                         f"[{lo:g}, {hi:g}] m/s ({plant.source}: [line] min_speed/max_speed)",
                         "" if v < 60 * lo else
                         f"found {v:g}, which looks like m/min or a scaled value")
        if not v > prev:
            raise r.fail(f"{where}.speed", v, f"a speed above the previous grid speed "
                         f"{prev:g} m/s (the grid is strictly increasing)", "")
        if abs(v - speeds[i]) > 1e-12 * max(abs(v), 1.0):
            raise r.fail(f"speeds_m_per_s[{i}]", speeds[i],
                         f"the grid speed of schedule[{i}].speed ({v:g} m/s)", "")
        prev = v


def _check_loops(r: _Reader, entry: dict, where: str, plant: Plant, ts: float,
                 smith: bool, resonant: bool = False) -> None:
    loops = r.table(r.get(entry, "loops", where, "an object with one loop per colour"),
                    f"{where}.loops")
    colours = [str(k) for k in range(2, plant.n_units + 1)]
    for k in colours:
        if k not in loops:
            others = sorted(set(map(str, loops)) - set(colours))
            raise GainsFileError(
                f"{r.file}: missing key '{where}.loops.{k}': expected one loop per colour "
                f"{', '.join(map(repr, colours))} (the print units 2..{plant.n_units})"
                + (f", found {', '.join(map(repr, others))} instead" if others else ""))
    for k in loops:
        if k not in colours:
            raise r.fail(f"{where}.loops.{k}", loops[k], "no loop of that name (colours "
                         f"{', '.join(map(repr, colours))})", "")
    s = COMPENSATOR_CHANNEL_SIGN
    sign_word = "<= 0" if s < 0 else ">= 0"
    why = ("the sign of the plant's compensator -> register channel: a lasting compensator "
           "move dl shifts the register by -dl, so the gains of u = -C e carry that sign; "
           "the other sign is positive feedback")
    for k in colours:
        lw = f"{where}.loops.{k}"
        loop = r.table(loops[k], lw, "an object with the loop's kp, ki, kd")
        g = {}
        for name in ("kp", "ki", "kd"):
            g[name] = r.number(r.get(loop, name, lw, f"a finite number ({name})"),
                               f"{lw}.{name}", f"a finite number {sign_word} ({name})")
        for name, scale, strict in (("kp", 1.0, False), ("ki", ts, True), ("kd", 1 / ts, False)):
            x = g[name]
            if x * s < 0 or (strict and x == 0):
                raise r.fail(f"{lw}.{name}", x, f"a number {'<' if s < 0 else '>'} 0"
                             if strict else f"a number {sign_word}",
                             f"found the opposite sign ({why})" if x != 0 else
                             "found 0 (no integral action: the register error would last)")
            if abs(x * scale) > LOOP_GAIN_MAX:
                unit = {"kp": "", "ki": f" x the repeat {ts:.4g} s",
                        "kd": f" / the repeat {ts:.4g} s"}[name]
                raise r.fail(f"{lw}.{name}", x, f"a per-repeat loop gain |{name}{unit}| <= "
                             f"{LOOP_GAIN_MAX:g} m/m (the channel's static gain is 1 m/m; "
                             "larger is unstable, likely a typing or unit mistake)",
                             f"found {abs(x * scale):.4g}")
        if resonant:
            terms = r.get(loop, "resonant", lw, "the loop's resonators (a list)")
            if not isinstance(terms, list):
                raise r.fail(f"{lw}.resonant", terms, "a list of resonators", None)
            for h, t in enumerate(terms):
                tw = f"{lw}.resonant[{h}]"
                t = r.table(t, tw, "a resonator (hz_per_mps, gain, phase_rad)")
                hz = r.number(r.get(t, "hz_per_mps", tw, "its frequency per m/s"),
                              f"{tw}.hz_per_mps", "a frequency per line speed >= 0 [Hz/(m/s)]")
                if hz < 0:
                    raise r.fail(f"{tw}.hz_per_mps", hz, "a frequency per line speed >= 0", "")
                kr = r.number(r.get(t, "gain", tw, "its gain [1/s]"), f"{tw}.gain",
                              "a finite gain [1/s]")
                if abs(kr * ts) > LOOP_GAIN_MAX:
                    raise r.fail(f"{tw}.gain", kr, f"a per-repeat gain |gain x {ts:.4g} s| <= "
                                 f"{LOOP_GAIN_MAX:g}", f"found {abs(kr * ts):.4g}")
                r.number(r.get(t, "phase_rad", tw, "its phase [rad]"), f"{tw}.phase_rad",
                         "a finite phase [rad]")
        if smith:
            r.integer(r.get(loop, "delay_samples", lw, "the model delay in repeats"),
                      f"{lw}.delay_samples")
            im = r.table(r.get(loop, "internal_model", lw, "the predictor's model (A, B, C0)"),
                         f"{lw}.internal_model")
            iw = f"{lw}.internal_model"
            nx, _ = r.array(r.get(im, "A", iw, "the model's A matrix"), f"{iw}.A", (None, None))
            r.array(im["A"], f"{iw}.A", (nx, nx))
            r.array(r.get(im, "B", iw, "the model's B matrix"), f"{iw}.B", (nx, 1))
            r.array(r.get(im, "C0", iw, "the delay-free model's C matrix"), f"{iw}.C0",
                    (1, nx))


def _check_coupled(r: _Reader, e: dict, where: str, plant: Plant, mpc: bool) -> None:
    N = plant.n_units
    dims = r.table(r.get(e, "dims", where, "the design's dimensions"), f"{where}.dims")
    dw = f"{where}.dims"
    d = {k: r.integer(r.get(dims, k, dw, "an integer"), f"{dw}.{k}", lo=0)
         for k in ("plant", "u", "e", "T")}
    for k, want in (("u", N - 1), ("e", N - 1), ("T", N + 1)):
        if d[k] != want:
            raise r.fail(f"{dw}.{k}", d[k], f"{want} for a press of {N} units", "")

    def mat(key: str, shape, integer: bool = False):
        return r.array(r.get(e, key, where, "an array"), f"{where}.{key}", shape, integer)

    n, _ = mat("A", (None, None))
    mat("A", (n, n))
    if n < d["plant"] + d["u"]:
        raise r.fail(f"{where}.dims.plant", d["plant"], f"at most the {n} states of A less "
                     f"the {d['u']} commands", "")
    mat("B", (n, d["u"]))
    mat("K", (d["u"], n))
    ny = d["e"] + d["T"]
    mat("Cm", (ny, n))
    mat("Rn", (ny, ny))
    (n_est,) = mat("est", (None,), integer=True)
    mat("P_kf", (n_est, n_est))
    for key in ("est", "known"):
        if key == "known" and key not in e:
            continue
        (m,) = mat(key, (None,), integer=True)
        for i, j in enumerate(e[key]):
            if not 0 <= j < n:
                raise r.fail(f"{where}.{key}[{i}]", j, f"a state index in 0..{n - 1}", "")
    rows, _ = mat("reduction_T", (None, d["plant"]))
    mat("reduction_Ti", (d["plant"], rows))
    mat("tension_operating_point_N", (N + 1,))
    for j, t in enumerate(e["tension_operating_point_N"]):
        if not t > 0:
            raise r.fail(f"{where}.tension_operating_point_N[{j}]", t,
                         "a tension > 0 [N]", "")
    blocks = r.get(e, "blocks", where, "the disturbance blocks' names")
    if not isinstance(blocks, list) or not all(isinstance(b, str) for b in blocks):
        raise r.fail(f"{where}.blocks", blocks, "an array of strings")
    hold = e.get("command_hold", "step")
    if hold not in ("ramp", "step"):
        raise r.fail(f"{where}.command_hold", hold, "'ramp' or 'step'",
                     None if not isinstance(hold, str) else "")
    if mpc:
        r.integer(r.get(e, "horizon", where, "the MPC horizon in repeats"),
                  f"{where}.horizon", lo=1)


def _schedule_entries(r: _Reader, sch: Any, key: str, speeds: list) -> list[tuple[str, dict]]:
    """``(where, entry)`` of a per-speed section's schedule ``key``, checked to
    have one entry per grid speed, each at its speed."""
    if not isinstance(sch, list) or len(sch) != len(speeds):
        raise r.fail(key, sch if not isinstance(sch, list) else show_len(sch),
                     f"an array of {len(speeds)} entries (one per grid speed)",
                     None if not isinstance(sch, list) else f"found {len(sch)} entries")
    out = []
    for i, (e, v) in enumerate(zip(sch, speeds, strict=True)):
        where = f"{key}[{i}]"
        e = r.table(e, where)
        sp = r.number(r.get(e, "speed", where, "the grid speed [m/s]"), f"{where}.speed")
        if abs(sp - float(v)) > 1e-9 * max(1.0, abs(float(v))):
            raise r.fail(f"{where}.speed", sp, f"the grid speed of schedule[{i}] ({v:g} m/s)",
                         "")
        out.append((where, e))
    return out


def _check_crank_ff(r: _Reader, ff: Any, plant: Plant, speeds: list) -> None:
    """The crank feed-forward's entry (:mod:`regctl.design.crankff`)."""
    ff = r.table(ff, "crank_ff", "an object (the crank feed-forward; regctl.design.crankff)")
    lines = r.get(ff, "lines", "crank_ff", "an array of the fed-forward lines")
    if not isinstance(lines, list) or not lines:
        raise r.fail("crank_ff.lines", lines, "a non-empty array of {unit, harmonic} objects")
    for i, ln in enumerate(lines):
        ln = r.table(ln, f"crank_ff.lines[{i}]", "an object {unit, harmonic}")
        k = r.integer(r.get(ln, "unit", f"crank_ff.lines[{i}]", "a unit number"),
                      f"crank_ff.lines[{i}].unit", lo=1)
        if k > plant.n_units:
            raise r.fail(f"crank_ff.lines[{i}].unit", k, f"a unit 1..{plant.n_units}", "")
        r.integer(r.get(ln, "harmonic", f"crank_ff.lines[{i}]", "a harmonic >= 1"),
                  f"crank_ff.lines[{i}].harmonic", lo=1)
    step = r.number(r.get(ff, "step", "crank_ff", "the LMS step"), "crank_ff.step",
                    "a step in [0, 0.5]")
    if not 0 <= step <= 0.5:
        raise r.fail("crank_ff.step", step, "a step in [0, 0.5]", "")
    amax = r.number(r.get(ff, "amplitude_max_m", "crank_ff", "m, the largest amplitude"),
                    "crank_ff.amplitude_max_m", "a number > 0 [m]")
    if not amax > 0:
        raise r.fail("crank_ff.amplitude_max_m", amax, "a number > 0 [m]", "")
    sch = r.get(ff, "schedule", "crank_ff", "one entry per grid speed")
    m = plant.n_units - 1
    for where, e in _schedule_entries(r, sch, "crank_ff.schedule", speeds):
        for key in ("weights", "paths"):
            r.array(r.get(e, key, where, f"{len(lines)} x {m} x 2 [re, im]"), f"{where}.{key}",
                    (len(lines), m, 2))
        paths = np.asarray(e["paths"], float)
        if np.any(np.hypot(paths[..., 0], paths[..., 1]) == 0):
            raise r.fail(f"{where}.paths", "a zero path", "non-zero loop paths g_kh (the LMS "
                         "divides by them)", "")


def _check_decoupling(r: _Reader, dc: Any, plant: Plant, speeds: list) -> None:
    """The decoupling filters' entry (:mod:`regctl.design.decouple`)."""
    dc = r.table(dc, "decoupling", "an object (the decoupling filters; regctl.design.decouple)")
    taps = r.integer(r.get(dc, "taps", "decoupling", "taps per filter"), "decoupling.taps",
                     lo=1)
    sch = r.get(dc, "schedule", "decoupling", "one entry per grid speed")
    for where, e in _schedule_entries(r, sch, "decoupling.schedule", speeds):
        r.array(r.get(e, "fir", where, f"{plant.n_units - 2} x {taps} taps"), f"{where}.fir",
                (plant.n_units - 2, taps))


def _check_mpc_weights(r: _Reader, doc: dict) -> None:
    o = r.table(r.get(doc, "mpc", "", "the MPC's weights"), "mpc")
    for k in ("q_error", "q_integral", "r_input", "r_rate", "soft_penalty", "e_max_m"):
        x = r.number(r.get(o, k, "mpc", "a finite number >= 0"), f"mpc.{k}",
                     "a finite number >= 0")
        if x < 0 or (k == "e_max_m" and x == 0):
            raise r.fail(f"mpc.{k}", x, "a number > 0 [m]" if k == "e_max_m"
                         else "a number >= 0", "")


def _plant_difference(r: _Reader, name: str, fp: str, plant: Plant, allow: bool) -> str:
    here = plant.fingerprint()
    if name == plant.name and fp == here:
        return ""
    what = []
    if name != plant.name:
        what.append(f"name {name!r}, the plant run is {plant.name!r}")
    if fp != here:
        what.append(f"plant fingerprint {fp!r}, the plant run has {here!r} (its parameters "
                    "differ, or the file was edited)")
    diff = (f"{r.file}: designed for another plant than {plant.source}: "
            + "; ".join(what))
    if not allow:
        raise GainsFileError(diff + "; give the plant it was designed on, re-run `regctl "
                                    "design` on this one, or pass --allow-other-plant to run "
                                    "it anyway (recorded in the outputs)")
    return diff

"""``regctl compare``: every design and open loop through the standard scenarios."""

from __future__ import annotations

import argparse
import glob
from pathlib import Path

from .checks import writable_output


def _cmd_compare(args: argparse.Namespace) -> int:
    from ..closedloop import (
        STANDARD_SCENARIOS,
        compare,
        harris_intervals,
        harris_table,
        minimum_variance_bound,
        other_registration_model,
        ramp_bound_targets,
        registration_label,
        targets,
        write_comparison,
    )
    from ..confidence import Estimate, format_estimate
    from ..design import strategies  # noqa: F401
    from ..design.engine import design
    from ..design.spec import load_design
    from ..errors import OutputExistsError, ScenarioError
    from ..fileio import check_outputs
    from ..harris import harris_target
    from ..plant import load_plant
    from ..rampbound import RampBoundError, load_bound
    from ..scenarios import BUILTIN, get_scenario, load_scenarios

    writable_output("--out", args.out, folder=True)
    plant = load_plant(args.plant)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise OutputExistsError(f"--out {out}: exists and is not a folder; expected the "
                                "folder of comparison.csv and comparison.json")
    user = load_scenarios(args.scenario_file) if args.scenario_file else {}
    clash = sorted(set(user) & set(BUILTIN))
    if clash:
        raise ScenarioError(
            f"{args.scenario_file}: scenario {clash[0]!r} has the name of a built-in one; "
            "expected another name (the comparison's targets are those of the built-in "
            "scenarios)")
    scenarios = tuple(args.scenarios.split(",")) if args.scenarios else None
    if scenarios is None and user:
        scenarios = (*STANDARD_SCENARIOS, *user)
    for name in scenarios or ():
        get_scenario(name, user).check(plant)  # unknown names: an error with a suggestion
    bounds = [load_bound(f) for f in args.ramp_bound or ()]
    for f, b in zip(args.ramp_bound or (), bounds, strict=True):
        if b.plant_fingerprint != plant.fingerprint():
            raise RampBoundError(
                f"--ramp-bound {f}: computed on plant {b.plant!r} (fingerprint "
                f"{b.plant_fingerprint}); expected this comparison's plant {plant.name!r} "
                f"({plant.fingerprint()}): run `regctl ramp-bound` on it")
        get_scenario(b.scenario, user).check(plant)
    files = []
    for pattern in args.designs:
        hits = sorted(glob.glob(pattern))
        if not hits:
            raise ValueError(f"--designs {pattern}: no such design file")
        files += hits
    # before a minute of runs: never over an input, nor over a comparison.csv
    # or comparison.json that regctl did not write (a user's own, in that folder)
    check_outputs([out / "comparison.csv", out / "comparison.json"],
                  [args.plant, args.scenario_file, *files, *(args.ramp_bound or ())],
                  manifest=out / "comparison.json")
    docs = {}
    for f in files:
        spec = load_design(f)
        docs[spec.name] = design(spec, plant, progress=True)
    speeds = tuple(float(v) for v in args.speeds.split(",")) if args.speeds else None
    for v in speeds or ():
        plant.check_speed(v, "--speeds")
    kw = {"extra": user} if scenarios is None else {"scenarios": scenarios, "extra": user}
    if args.warmup is not None and not args.warmup >= 0:
        raise ValueError(f"--warmup = {args.warmup}: expected a time >= 0 s")
    seeds = parse_seeds(args.seeds)
    rows = compare(plant, docs, speeds=speeds, seed=seeds, progress=True, warmup=args.warmup,
                   bounds=bounds, **kw)
    model = registration_label(plant)
    for r in rows:
        r["press_model"] = model
    extra = {"plant": plant.name, "designs": {n: d["spec_met"] for n, d in docs.items()},
             "targets": targets(rows), "press_model": model}
    if bounds:
        extra["targets"]["ramp_bound"] = ramp_bound_targets(rows, bounds)
    cross = []
    if args.cross_model:
        other = other_registration_model(plant)
        print(f"cross-model: the same gains on {plant.name} under the "
              f"{registration_label(other)} registration model")
        cross = compare(other, docs, speeds=speeds, seed=seeds, progress=True,
                        warmup=args.warmup, **kw)
        for r in cross:
            r["press_model"] = registration_label(other)
        extra["cross_model"] = {"press_model": registration_label(other),
                                "targets": targets(cross)}
    if any(r["scenario"] == "tension-noise" for r in rows):
        v = plant.line.nominal_speed
        if any(r["scenario"].startswith("tension-noise ") for r in rows):
            try:
                mv = minimum_variance_bound(plant, v)
            except ArithmeticError as err:  # the comparison itself is still written
                extra["harris_error"] = str(err)
                print(f"Harris index not computed: {err}")
            else:
                extra["harris"] = harris_table(rows, plant, v, mv)
                extra["targets"]["harris"] = harris_target(extra["harris"])
                extra["harris_intervals"] = harris_intervals(rows, plant, v, mv)
    write_comparison(rows + cross, args.out, extra)
    t = extra["targets"]
    print(f"baseline: {t['baseline']}")
    print(f"intervals: {100 * t['level']:.0f} % over {len(seeds)} seed(s) "
          f"({_seed_text(seeds)}); each seed's mean over colours and speeds is one replicate")
    for sc, e in t["peak_reduction"].items():
        for name, fig in e["figures"].items():
            mean = format_estimate(Estimate.from_dict(fig["mean"]), 1e6, "µm")
            worst = format_estimate(Estimate.from_dict(fig["worst"]), 1e6, "µm")
            print(f"{sc}: {name}: mean peak {mean}; worst colour {fig['worst_colour']} {worst}")
        if "best_coupled" in e:
            ri = e.get("reduction_interval")
            ci = (f" ({format_estimate(Estimate.from_dict(ri), 100, '%')} paired over seeds)"
                  if ri else "")
            line = (f"{sc}: best coupled design {e['best_coupled']} cuts the mean peak error by "
                    f"{100 * e['reduction_vs_open_loop']:.1f} % against the registered open "
                    f"loop{ci}")
            if "beats_pid" in e:
                sep = ("separated" if e["beats_pid_separated"]
                       else "not separated by the paired interval")
                line += f"; beats PID: {e['beats_pid']} ({sep})"
            print(line)
    for e in t.get("ramp_bound", []):
        print(f"ramp bound ({e['conditions']}): {1e6 * e['bound_m']:.1f} µm mean peak "
              f"(replayed on the nonlinear press {1e6 * e['replayed_m']:.1f} µm); the runs "
              "below have sensor noise, the bound none")
        for name, f in e["strategies"].items():
            mean = format_estimate(Estimate.from_dict(f["mean_peak"]), 1e6, "µm")
            ratio = format_estimate(Estimate.from_dict(f["ratio"]), digits=2)
            print(f"  {e['rows_scenario']}: {name}: mean peak {mean}; achieved/bound {ratio}")
        if "best" in e:
            print(f"  best {e['best']}: {e['best_ratio']:.2f} x the bound (target <= "
                  f"{e['target_ratio']:.2f}: {'met' if e['within_target'] else 'not met'})")
    if t.get("harris"):
        h = t["harris"]
        print(f"Harris index: best {h['best_strategy']} {h['harris_index']:.2f} over all "
              f"colours (target <= {h['target']:g}: "
              f"{'met' if h['meets_target'] else 'not met'}; worst colour "
              f"{h['worst_colour']}: {h['worst_colour_index']:.2f})")
    if cross:
        xt = extra["cross_model"]["targets"]["peak_reduction"]
        for sc, e in t["peak_reduction"].items():
            for name, fig in e["figures"].items():
                other_fig = xt.get(sc, {}).get("figures", {}).get(name)
                if other_fig is None:
                    continue
                a = format_estimate(Estimate.from_dict(fig["mean"]), 1e6, "µm")
                b = format_estimate(Estimate.from_dict(other_fig["mean"]), 1e6, "µm")
                print(f"{sc}: {name}: mean peak {a} on {model}, {b} on "
                      f"{extra['cross_model']['press_model']}")
    for s, hi in extra.get("harris_intervals", {}).items():
        need = hi["seeds_for_precision"]
        print(f"Harris index {s} all colours: "
              f"{format_estimate(Estimate.from_dict(hi), digits=2)} over seeds"
              + (f"; a {100 * hi['precision']:.0f} % half-width needs about {need} seeds"
                 if need is not None else ""))
    for s, n in t["violations"].items():
        print(f"{s}: {n} limit violations")
    for h in extra.get("harris", []):
        if h["unit"] == 0:
            print(f"Harris index {h['strategy']} all colours: {h['harris_index']:.2f} "
                  f"(sum of variances over the benchmark's)")
            continue
        print(f"Harris index {h['strategy']} colour {h['unit']}: {h['harris_index']:.2f} "
              f"(RMS {1e6 * h['variance'] ** 0.5:.2f} µm, benchmark "
              f"{1e6 * h['mv_bound'] ** 0.5:.2f} µm, linear open loop "
              f"{1e6 * h['linear_open_loop_variance'] ** 0.5:.2f} µm)")
    print(f"wrote {Path(args.out) / 'comparison.csv'} and comparison.json ({len(rows)} rows)")
    return 0


def parse_seeds(text: str) -> tuple[int, ...]:
    """``--seeds``: comma-separated seeds and ranges (``0-5``), each >= 0."""
    seeds: list[int] = []
    for part in text.split(","):
        a, sep, b = part.strip().partition("-")
        try:
            lo, hi = int(a), int(b) if sep else int(a)
        except ValueError:
            raise ValueError(f"--seeds {text}: expected integers >= 0 or ranges like 0-5, "
                             f"got {part.strip()!r}") from None
        if lo < 0 or hi < lo:
            raise ValueError(f"--seeds {text}: expected integers >= 0 and ranges low-high, "
                             f"got {part.strip()!r}")
        seeds += [s for s in range(lo, hi + 1) if s not in seeds]
    return tuple(seeds)


def _seed_text(seeds: tuple[int, ...]) -> str:
    if len(seeds) > 2 and seeds == tuple(range(seeds[0], seeds[-1] + 1)):
        return f"{seeds[0]}-{seeds[-1]}"
    return ",".join(map(str, seeds))


def register(sub) -> None:
    p = sub.add_parser("compare", help="validate designs in closed loop on the nonlinear press",
                       description="Run every design and open loop through the standard "
                                   "scenarios at low, nominal and maximum speed.")
    p.add_argument("plant", nargs="?", default=None, help="plant (default press8)")
    p.add_argument("--designs", nargs="+", required=True, help="design files or globs")
    p.add_argument("--scenarios", help="comma-separated scenario names (default: all the "
                                       "standard ones and those of --scenario-file)")
    p.add_argument("--scenario-file", help="TOML file with [scenario.<name>] tables (names "
                                           "other than the built-in ones)")
    p.add_argument("--speeds", help="comma-separated speeds [m/s] (default: low, nominal, max)")
    p.add_argument("--warmup", type=float, default=None,
                   help="seconds each run is preceded by with the controller running and "
                        "not scored (default: 60 print repeats at the run's initial speed; "
                        "0: controllers switched on at t = 0)")
    p.add_argument("--seeds", default="0",
                   help="seeds of the noise, comma-separated or ranges (0-5); every run is "
                        "made at each and the targets average over them, with each seed's "
                        "figure beside (default 0)")
    p.add_argument("--cross-model", action="store_true",
                   help="also run every design on the press under the other registration "
                        "model (eq 19 <-> material tracking); rows carry press_model")
    p.add_argument("--ramp-bound", nargs="+", metavar="BOUND.json",
                   help="ramp bounds from `regctl ramp-bound`: every design also runs on each "
                        "bound's ramp under its conditions, scored as achieved/bound")
    p.add_argument("--out", default="comparison", help="output folder")
    p.set_defaults(func=_cmd_compare)

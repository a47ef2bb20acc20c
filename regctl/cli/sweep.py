"""``regctl sweep``: Monte Carlo over plant parameters and designs, on Dask."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .checks import writable_output

#: The page's figures (written with summary.json).
IMAGES = ("distributions.png", "tolerance.png", "sensitivity.png")


def _cmd_sweep(args: argparse.Namespace) -> int:
    try:
        import distributed  # noqa: F401
        import pyarrow  # noqa: F401
    except ImportError as err:
        raise ValueError(f"regctl sweep needs dask.distributed and pyarrow ({err}); install "
                         "them with: pip install 'regctl[sweep]'") from None
    from ..errors import OutputExistsError
    from ..fileio import check_outputs
    from ..sweep.execute import design_nominal, execute, plan, rows_of, stored_results
    from ..sweep.results import write_outputs
    from ..sweep.spec import draw_samples, load_sweep

    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers {args.workers}: expected a number of workers >= 1")
    if args.scheduler is not None and args.workers is not None:
        raise ValueError("--workers applies to the local cluster; with --scheduler the "
                         "cluster's own workers run the tasks: give one of them")
    out = Path(args.out)
    writable_output("--out", out, folder=True)
    if out.exists() and not out.is_dir():
        raise OutputExistsError(f"--out {out}: exists and is not a folder; expected the "
                                "sweep's folder (tasks/, runs.parquet, summary.json)")
    spec = load_sweep(args.sweep)
    outputs = [out / "runs.parquet", out / "summary.json", out / "index.html",
               *(out / i for i in IMAGES)]
    check_outputs(outputs, spec.inputs(), manifest=out / "summary.json")
    samples = draw_samples(spec)
    docs = design_nominal(spec, out, progress=True)
    planned = plan(spec, samples, docs)
    stats = execute(planned, out, scheduler=args.scheduler, workers=args.workers,
                    progress=not args.quiet)
    print(f"{stats.tasks} tasks: {stats.stored_before} already stored, {stats.computed} "
          f"computed in {stats.wall_s:.1f} s"
          + (f" on {stats.workers} worker(s)" if stats.computed else ""))
    rows = rows_of(planned, samples, stored_results(planned, out))
    params = [c for u in spec.uncertainty for c in u.columns(spec.plant)]
    meta = {"name": spec.name, "description": spec.description, "plant": spec.plant.name,
            "plant_fingerprint": spec.plant.fingerprint(), "sweep_file": spec.source,
            "sweep_sha256": spec.sha256, "samples": spec.samples, "sampler": spec.sampler,
            "sampler_seed": spec.sampler_seed, "tolerance_m": spec.tolerance,
            "redesign": spec.redesign, "strategies": [d.name for d in spec.designs],
            "scenarios": list(spec.scenarios), "speeds_m_per_s": list(spec.speeds),
            "seeds": list(spec.seeds), "duration_s": spec.duration, "warmup_s": spec.warmup,
            "uncertainty": [u.to_dict() for u in spec.uncertainty],
            "tasks": stats.tasks, "this_run": stats.to_dict(),
            "design_spec_met": {n: d.get("spec_met") for n, d in docs.items() if d}}
    doc = write_outputs(rows, params, out, meta)
    for s, byc in doc["summary"].items():
        for sc, g in byc.items():
            w, pk = g["within_tolerance"], g["peak_error_m"]
            med = f"median peak {1e6 * pk['q50']:.2f} µm, p95 {1e6 * pk['q95']:.2f} µm; " \
                if pk else ""
            top = g["sensitivity"][0] if g["sensitivity"] else None
            top_txt = (f"; most sensitive to {top['parameter']} (rho {top['spearman_rho']:+.2f})"
                       if top and top["spearman_rho"] is not None else "")
            bad = (f"; {g['diverged_runs']} diverged, {g['failed_runs']} failed"
                   if g["diverged_runs"] or g["failed_runs"] else "")
            print(f"{s} / {sc}: {med}P(within ±{1e6 * spec.tolerance:g} µm) = {w['p']:.3f} "
                  f"[{w['low']:.3f}, {w['high']:.3f}] over {w['n']} runs{top_txt}{bad}")
    print(f"wrote {out / 'runs.parquet'} ({len(rows)} rows), summary.json and index.html",
          file=sys.stdout)
    return 0


def register(sub) -> None:
    p = sub.add_parser("sweep", help="Monte Carlo over plant parameters and designs on Dask",
                       description="Run every design on plant samples drawn from the sweep "
                                   "file's [uncertainty] table, through its scenarios, "
                                   "speeds and seeds, on a Dask cluster; store each run as "
                                   "it completes (a re-run computes only what is missing).")
    p.add_argument("sweep", help="sweep file (TOML; see docs/sweep.md)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--scheduler", help="address of a running Dask scheduler, "
                                       "tcp://HOST:PORT (default: a local cluster)")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes of the local cluster (default: one per core)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=_cmd_sweep)

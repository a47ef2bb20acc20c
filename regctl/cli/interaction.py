"""``regctl interaction``: how strongly the print units interact (issue 26).

Thin: parses, calls :func:`regctl.interaction.analyse`, writes
``interaction.json`` and ``interaction.png`` together atomically
(:func:`regctl.fileio.atomic_write_many`) and prints the plain-language
reading.
"""

from __future__ import annotations

import argparse
import io
from pathlib import Path

from .checks import writable_output


def _cmd_interaction(args: argparse.Namespace) -> int:
    from ..errors import OutputExistsError
    from ..fileio import atomic_write_many, check_outputs
    from ..interaction import InteractionError, analyse
    from ..plant import load_plant
    from ..report.figures import interaction_figure
    from ..report.summary import jsonable

    out = Path(args.out)
    writable_output("--out", out, folder=True)
    if out.exists() and not out.is_dir():
        raise OutputExistsError(f"--out {out}: exists and is not a folder; expected the folder "
                                "for interaction.json and interaction.png")
    js, png = out / "interaction.json", out / "interaction.png"
    check_outputs([js, png], [args.plant], manifest=js)
    plant = load_plant(args.plant)
    speeds = speeds_of(args.speeds, plant, InteractionError)
    result = analyse(plant, speeds)
    doc = jsonable(result.to_dict(traces=args.traces))
    fig = interaction_figure(None, doc)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    data = buf.getvalue()

    def write_png(f) -> None:
        f.flush()
        f.buffer.write(data)
        f.buffer.flush()

    atomic_write_many({png: write_png}, manifest=js, meta=doc, indent=None)
    print(f"plant {plant.name}: interaction between units at "
          + ", ".join(f"{60 * s.speed:.0f} m/min" for s in result.speeds)
          + f" ({result.seconds:.1f} s)")
    for line in result.reading:
        print(f"- {line}")
    print(f"wrote {js} and {png}")
    return 0


def register(sub) -> None:
    """Add the ``interaction`` subcommand."""
    p = sub.add_parser(
        "interaction", help="how strongly the units interact: RGA over frequency, how far a "
                            "step at one unit travels downstream",
        description="From the linear plants at each speed: the relative gain array of the "
                    "compensator commands to the registers over frequency (exact delays), "
                    "and the register response of every colour to a step of each "
                    "compensator, of a torque on each print cylinder and of the web "
                    "compliance of each span (peak, final value, settling); with a "
                    "plain-language reading.  Writes interaction.json and interaction.png.")
    p.add_argument("plant", nargs="?", default=None,
                   help="plant TOML file or embedded press name (default: press8)")
    p.add_argument("--speeds", default=None,
                   help="comma-separated line speeds [m/s] or min, nominal, max (default "
                        "min,nominal,max)")
    p.add_argument("--traces", action="store_true",
                   help="also write every step response's samples into interaction.json")
    p.add_argument("--out", default="interaction",
                   help="folder for interaction.json and interaction.png (default "
                        "./interaction)")
    p.set_defaults(func=_cmd_interaction)


def speeds_of(text: str | None, plant, error: type[Exception] = ValueError
              ) -> list[float] | None:
    """``--speeds``: names ``min``, ``nominal``, ``max`` or numbers [m/s]."""
    from .checks import parse_speeds

    if text is None:
        return None
    return parse_speeds(text, error=error, names={"min": plant.line.min_speed,
                                                  "nominal": plant.line.nominal_speed,
                                                  "max": plant.line.max_speed})

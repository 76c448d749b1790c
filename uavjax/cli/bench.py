"""``uavjax bench``: throughput figures as JSON lines."""

from __future__ import annotations

from uavjax.experiments.bench import run


def register_cli(sub) -> None:
    p = sub.add_parser("bench", help="throughput of the batched loop (JSON lines)")
    p.add_argument("--worlds", default="256,1024", help="comma-separated world counts")
    p.add_argument("--steps", type=int, default=500, help="physics steps per run")
    p.add_argument(
        "--stages",
        default="mjx_step,closed_loop,crazyflow",
        help="comma-separated: mjx_step, closed_loop, closed_loop_nocontact, closed_loop_analytic, "
        "closed_loop_landed, crazyflow, sweep, "
        "vision (camera frames/s and CNN tiles/s; --worlds is the frame count)",
    )
    p.add_argument("--sweep", default=None, help="sweep TOML file of the sweep stage (default: the built-in one)")
    p.add_argument("--chunk", type=int, default=None, help="worlds per chunk of the sweep stage (default: automatic)")
    p.add_argument("--save", default=None, help="sweep stage: write the result columns to this .npz file")
    p.set_defaults(
        func=lambda a: (
            run(
                [int(x) for x in a.worlds.split(",")],
                a.steps,
                a.stages.split(","),
                sweep_file=a.sweep,
                chunk=a.chunk,
                save=a.save,
            )
            and 0
        )
    )

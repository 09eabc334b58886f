"""``lidarcal demo``: simulate a mission and run the whole chain, ending in an HTML report."""
from __future__ import annotations

import sys

from .common import add_common, check_numbers, progress_bar, run_files


def register(sub) -> None:
    p = sub.add_parser("demo", help="run the whole chain on the built-in simulated mission",
                       description="Simulate a mission, calibrate, correct, rasterise, classify and "
                                   "assess it, and write one HTML report.")
    p.add_argument("--out", default="demo-out", help="output folder (default: demo-out)")
    p.add_argument("--preset", default="bcit", choices=("bcit", "small"), help="simulated mission (default bcit)")
    p.add_argument("--seed", type=int, default=1)
    add_common(p)
    p.set_defaults(func=_run)


def _run(args) -> int:
    from ..demo import run_demo

    check_numbers(args, "seed")
    run_files(folders=[("--out", args.out)])
    bar = progress_bar("demo", not args.no_progress)

    def announce(line: str) -> None:     # one line per step, above the progress bar
        if bar is None:
            print(line, flush=True)
        else:
            from tqdm import tqdm

            tqdm.write(line, file=sys.stdout)

    run_demo(args.out, preset=args.preset, seed=args.seed, progress=bar, announce=announce)
    return 0

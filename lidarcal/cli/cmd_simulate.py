"""``lidarcal simulate``: write a simulated LiDAR mission (strips, trajectory, control, truth)."""
from __future__ import annotations

from .common import add_common, check_numbers, progress_bar, run_files


def register(sub) -> None:
    p = sub.add_parser(
        "simulate", help="simulate an airborne LiDAR mission with known biases and truth",
        description="Simulate a mission: one LAZ per strip, the trajectory (SBET and CSV), "
                    "control.csv, truth.npz and mission.json in --out. Deterministic for a --seed.")
    p.add_argument("--preset", default="small", choices=("bcit", "small"),
                   help="bcit: the Habib et al. (2011) dataset; small: a fast reduced mission (default)")
    p.add_argument("--out", required=True, help="output folder (created if missing)")
    p.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    p.add_argument("--biases", default=None,
                   help="injected biases: JSON object (e.g. '{\"dr\": 0.1}', m / rad / unitless), a JSON "
                        "file, or 'zero' for the noise-floor mission (default: Habib Table 2 exp. II)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                   help="override a preset setting, e.g. --set range_sigma_m=0 (repeatable)")
    p.add_argument("--workers", type=int, default=1,
                   help="processes simulating strips in parallel (default 1; each needs ~1 GB for bcit); "
                        "the result does not depend on it")
    add_common(p)
    p.set_defaults(func=_run)


def _run(args) -> int:
    import json

    from ..errors import InputError
    from ..simulate import simulate

    overrides = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            raise InputError(f"--set {item!r}: use KEY=VALUE with a JSON value, e.g. range_sigma_m=0")
        try:
            overrides[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            raise InputError(f"--set {item!r}: the value is not JSON (quote strings: key='\"text\"')") from None
    check_numbers(args, "seed", "workers")
    workers = args.workers
    biases_file = None
    if args.biases and not args.biases.strip().startswith("{") and args.biases.strip().lower() != "zero":
        biases_file = args.biases
    run_files(inputs=[("--biases", biases_file)], folders=[("--out", args.out)])
    from pathlib import Path

    out = Path(args.out)
    if out.is_dir() and any(out.iterdir()) and not (out / "mission.json").is_file():
        # strip1.laz, trajectory_sbet.out, control.csv of a real project must not be replaced
        raise InputError(f"--out {out} holds files and is not a simulated mission (no mission.json); choose "
                         "a new or empty folder")
    from ..simulate.run import resolve_biases

    resolve_biases(args.biases)   # NaN/unknown biases refused before the folder is created
    m = simulate(preset=args.preset, out_dir=args.out, seed=args.seed, biases=args.biases,
                 overrides=overrides or None, progress=progress_bar("simulate", not args.no_progress),
                 workers=workers)
    n = sum(s["points"] for s in m.meta["strips"])
    print(f"{len(m.strip_paths)} strips, {n} points -> {m.out.resolve()}")
    return 0

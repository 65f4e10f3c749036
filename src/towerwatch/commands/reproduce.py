"""`towerwatch reproduce --out DIR [--seed N]`: the paper's experiments on the simulated set-up."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from towerwatch.geometry.errors import InputError
from towerwatch.sim.scene import load_scene


def register(sub: Any) -> None:
    """Add the `reproduce` subcommand."""
    p = sub.add_parser("reproduce", help="re-run the seed paper's experiments in simulation")
    p.add_argument("--out", required=True, help="directory for report.md, figures, results.json")
    p.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    p.add_argument("--scene", default="paper", help="built-in scene name or scene JSON file")
    p.add_argument(
        "--target-seeds", type=int, default=30, help="seeds for the target statistics (default 30)"
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Run everything and write the report; print where it went and the headline figures."""
    from towerwatch.reproduce.report import run_all, write_report

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} exists and is not a directory")
    if args.target_seeds < 1:
        raise InputError("--target-seeds must be at least 1")
    try:
        scene = load_scene(args.scene)
    except (FileNotFoundError, ValueError) as exc:
        raise InputError(f"scene: {exc}") from None
    run_ = run_all(scene, args.seed, args.target_seeds)
    write_report(out, scene, run_)
    r = run_["results"]
    return {
        "report": str(out / "report.md"),
        "results": str(out / "results.json"),
        "table3": {
            k: {
                "me_percent": v["me_percent"],
                "se_m": v["se_m"],
                "mean_abs_rel_error_percent": v["mean_abs_rel_error_percent"],
            }
            for k, v in r["table3"].items()
        },
        "targets_median": r["targets"]["median"],
        "coverage_1sigma": r["targets"]["coverage_1sigma"],
        "seconds": r["timings"]["total_s"],
    }

"""`towerwatch fit-conductors --config TOWER.toml CAL.json LEFT RIGHT [--marks MARKS.json]`.

Measures each configured phase's sag from a stereo pair taken at the view's presets, for staff
to compare with the configured `sag_m` (temperature and load change it by metres) before they
update the config:
- without `--marks`, each phase's configured catenary is traced across in the left image,
  matched into the right one and refitted through its surveyed attachments
  (`vision.conductors.refit_conductor`);
- with `--marks` (`{"marks": {"A": [[u, v], ...]}}`, left-image pixels staff clicked on the
  line), the phases listed there are fitted to the refined marks through their attachments
  (`vision.conductors.fit_conductor_from_marks`).

The answer is `{"conductors": [{"name", "model_sag_m", "sag_m", "sigma_sag_m", "rms_m",
"points_used", "refused": {reason: count}, "error"}]}`; a phase that cannot be measured well
enough has `sag_m` null and `error` saying why (too few points matched, sigma or scatter over
the limit). Unusable input (images, calibration, config, marks) is an InputError: exit 2.
"""

from __future__ import annotations

import argparse
from typing import Any

from towerwatch.commands.match import read_pair
from towerwatch.config.loader import ConfigError, load_config
from towerwatch.fileio import read_json
from towerwatch.formats.calibration_file import calibration_from_dict
from towerwatch.formats.conductor_marks import parse_marks
from towerwatch.geometry.errors import InputError
from towerwatch.monitoring.runtime import config_conductors
from towerwatch.vision.conductors import measure_conductors


def register(sub: Any) -> None:
    """Add the `fit-conductors` subcommand."""
    p = sub.add_parser("fit-conductors", help="measure the conductors' sag from a stereo pair")
    p.add_argument("--config", required=True, help="tower config (TOML): conductors")
    p.add_argument("calibration", help="calibration file of the view (towerwatch.calibration/1)")
    p.add_argument("left_image", help="left image at the view's preset")
    p.add_argument("right_image", help="right image, same size")
    p.add_argument("--marks", default=None, help='{"marks": {"A": [[u, v], ...]}} (left pixels)')
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Each phase measured, or its reason."""
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        raise InputError(str(exc)) from None
    models = {c.name: c for c in config_conductors(config)}
    if not models:
        raise InputError(f"config {args.config} lists no conductors")
    cal = calibration_from_dict(read_json(args.calibration, "calibration"))
    marks = None
    if args.marks is not None:
        marks = parse_marks(read_json(args.marks, "marks"), set(models))
    left, right = read_pair(args.left_image, args.right_image, cal.image_size)
    answers = [
        r.as_dict() for r in measure_conductors(left, right, cal, list(models.values()), marks)
    ]
    return {
        "measured": sum(a["sag_m"] is not None for a in answers),
        "conductors": answers,
    }

"""`mavrl config check FILE` and `mavrl config schema`: validate a calibration file, list every key."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("config", help="validate a calibration file or list every key with its range",
                       description="Validate a calibration TOML file against the schema (unknown keys, "
                                   "types and ranges), or print the schema.")
    s = p.add_subparsers(dest="config_cmd", required=True, metavar="{check,schema}")
    c = s.add_parser("check", help="validate FILE; exit 1 with one line naming file, key, value and range")
    c.add_argument("file", help="calibration TOML file, e.g. calibration/sim.toml")
    c.set_defaults(func=_check)
    sc = s.add_parser("schema", help="print every key with its default, range and meaning")
    sc.set_defaults(func=_schema)


def _check(args: argparse.Namespace) -> int:
    from mavrl_deploy.config import load_drone_config

    cfg = load_drone_config(args.file)
    print(f"{args.file}: ok ({cfg.name}: {cfg.airframe.mass_kg} kg, camera {cfg.camera.width_px}x"
          f"{cfg.camera.height_px}, mavlink {cfg.mavlink.url})")
    return 0


def _schema(args: argparse.Namespace) -> int:
    from mavrl_deploy.config import describe

    print("\n".join(describe()))
    return 0

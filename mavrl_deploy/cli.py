"""The `mavrl` entry point: one subcommand per module in mavrl_deploy/commands/."""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from mavrl_deploy import __version__

# Each module adds its own subparser; listed in the order `mavrl --help` shows them.
COMMAND_MODULES = (
    "mavrl_deploy.commands.config_cmd",
    "mavrl_deploy.commands.train_cmd",
    "mavrl_deploy.commands.export_cmd",
    "mavrl_deploy.commands.finetune_cmd",
    "mavrl_deploy.commands.sim_cmd",
    "mavrl_deploy.commands.camera_bridge_cmd",
    "mavrl_deploy.commands.log_cmd",
    "mavrl_deploy.commands.fly_cmd",
    "mavrl_deploy.commands.dryrun_cmd",
    "mavrl_deploy.commands.bench_cmd",
    "mavrl_deploy.commands.calibrate_cmd",
    "mavrl_deploy.commands.service_cmd",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mavrl",
        description="Fly the MAVRL obstacle-avoidance network on a drone, or in the built-in simulator.",
    )
    parser.add_argument("--version", action="version", version=f"mavrl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from mavrl_deploy.config import ConfigError

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"mavrl: config error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # The reader of our stdout went away (`mavrl log info X | head`): stop quietly, as coreutils do.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())

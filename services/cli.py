"""The `artrack` command: parses arguments and hands over to the module of each subcommand.

Each subcommand module has ``add_arguments(parser)`` and ``run(args) -> int``. Only the module of the
command being run is imported, so `artrack s300 decode` does not pay for matplotlib.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from common.errors import InputError

#: command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("services.observe.demo", "the embedded default: sim + pipeline under supervisord, report"),
    "up": ("services.observe.up", "the services of one robot under supervisord, for a real scanner"),
    "router": ("services.router", "a Zenoh router for this robot"),
    "driver": ("services.driver.service", "publish scans from an S300, a capture or a recording"),
    "background": ("services.background.service", "stationary background attenuation"),
    "classifier": ("services.classifier.service", "clustering, features and on-line Fuzzy ART"),
    "tracker": ("services.tracker.service", "JPDA-IMM multi-target tracking"),
    "sim": ("services.sim.service", "simulated world writing S300 telegrams to a pseudo-terminal"),
    "s300": ("services.driver.capture", "S300 telegram tools (decode a raw capture)"),
    "eval": ("services.eval.run", "run the pipeline on a scenario or recording (or a suite of them) and score it"),
    "scenarios": ("services.sim.scenarios_cli", "generate scenario files of the procedural suite"),
    "bench": ("services.eval.bench", "the performance suite"),
    "params": ("services.params", "print the effective parameter tree as TOML"),
    "watch": ("services.observe.watch", "live terminal view of a robot's tracks and health"),
    "foxglove": ("services.observe.foxglove", "live Foxglove WebSocket view"),
    "record": ("services.observe.record", "record every artrack topic to MCAP"),
    "replay": ("services.observe.replay", "replay an MCAP recording onto the bus"),
    "ros2": ("services.ros2.service", "rmw_zenoh bridge: ROS 2 messages out and in"),
}


def _top_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="artrack",
        description="Find, learn and track moving objects around a robot from one 2D laser scanner.",
        epilog="commands:\n" + "\n".join(f"  {c:<11} {h}" for c, (_, h) in COMMANDS.items()),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("command", choices=sorted(COMMANDS), metavar="COMMAND")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        _top_parser().parse_args(argv[:1] or ["--help"])
        return 2
    command, rest = argv[0], argv[1:]
    module_name, help_text = COMMANDS[command]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"artrack {command}", description=(module.__doc__ or help_text))
    module.add_arguments(parser)
    args = parser.parse_args(rest)
    try:
        return int(module.run(args) or 0)
    except InputError as exc:
        # a bad file, flag, parameter file, preset or --set (common/errors.py): one line, no traceback
        print(f"artrack {command}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

"""`artrack params [--preset NAME] [--params FILE] [--set KEY=VALUE]`: print the effective parameter tree as
TOML (tables scanner, background, classifier, tracker; common/config.py documents every key), so that a user
can start a parameter file from it. The first line is a comment with the tree's hash."""

from __future__ import annotations

import argparse
import sys

from common.config import add_params_arguments, params_from_args, presets


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_params_arguments(p)
    p.add_argument("--list-presets", action="store_true", help="print the preset names and exit")


def run(args: argparse.Namespace) -> int:
    if args.list_presets:
        print("\n".join(presets()))
        return 0
    params = params_from_args(args)
    sys.stdout.write(f"# artrack parameters, hash {params.hash}\n" + params.to_toml())
    return 0

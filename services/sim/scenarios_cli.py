"""`artrack scenarios generate --seed N [--count K] --out DIR`: K scenario files of the procedural suite
(``services/sim/generate.py``), file i from seed N + i, named ``gen-<seed>.toml``; the same seed writes the
same file, byte for byte. Seeds 0–99 are for development, 1000–1099 for reporting (tune nothing on them).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    g = sub.add_parser("generate", help="write scenario files drawn from the procedural distribution")
    g.add_argument("--seed", type=int, required=True, metavar="N", help="seed of the first file")
    g.add_argument("--count", type=int, default=1, metavar="K", help="number of files (seeds N … N+K-1)")
    g.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder for the .toml files")


def run(args: argparse.Namespace) -> int:
    from services.sim.generate import GenerationError, generate_scenario, scenario_file_name

    if args.seed < 0 or args.count < 1:
        print("artrack scenarios generate: --seed must be ≥ 0 and --count ≥ 1", file=sys.stderr)
        return 2
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"artrack scenarios generate: cannot create {args.out}: {exc}", file=sys.stderr)
        return 2
    for seed in range(args.seed, args.seed + args.count):
        try:
            text = generate_scenario(seed)
        except GenerationError as exc:
            print(f"artrack scenarios generate: seed {seed}: {exc}", file=sys.stderr)
            return 1
        path = args.out / scenario_file_name(seed)
        path.write_text(text, encoding="utf-8")
        print(path)
    return 0

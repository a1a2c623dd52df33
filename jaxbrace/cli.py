"""Command line: `jaxbrace hold` (open-loop job) and later jobs."""

import argparse


def main(argv=None):
    parser = argparse.ArgumentParser(prog="jaxbrace", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    hold = sub.add_parser("hold", help="open-loop rollout holding the -12 mm pose (results/hold/)")
    hold.add_argument("--out", default="results/hold")
    hold.add_argument("--brace", default=None, help="brace TOML (default configs/brace.toml)")
    hold.add_argument("--torso", default=None, help="torso TOML (default configs/torso.toml)")
    hold.add_argument("--scenario", default=None, help="scenario TOML (default configs/scenario.toml)")
    args = parser.parse_args(argv)

    if args.command == "hold":
        from ._hold import run_hold

        run_hold(args.out, args.brace, args.torso, args.scenario)


if __name__ == "__main__":
    main()

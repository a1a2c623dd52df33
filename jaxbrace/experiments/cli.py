"""jaxbrace command line: `jaxbrace reproduce` (the paper's experiments), `jaxbrace hold` (open loop)."""

import argparse


def main(argv=None):
    parser = argparse.ArgumentParser(prog="jaxbrace", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    hold = sub.add_parser("hold", help="open-loop rollout holding the -12 mm pose (results/hold/)")
    hold.add_argument("--out", default="results/hold")
    hold.add_argument("--brace", default=None, help="brace TOML (default configs/brace.toml)")
    hold.add_argument("--torso", default=None, help="torso TOML (default configs/torso.toml)")
    hold.add_argument("--scenario", default=None, help="scenario TOML (default configs/scenario.toml)")
    rep = sub.add_parser("reproduce", help="the paper's Tables 4-5 and Figures 7-14 (results/reproduction/, "
                                           "results/REPRODUCTION.md)")
    rep.add_argument("--out", default="results")
    args = parser.parse_args(argv)

    if args.command == "hold":
        from .hold import run_hold

        run_hold(args.out, args.brace, args.torso, args.scenario)
    elif args.command == "reproduce":
        from .reproduce import run_reproduce

        run_reproduce(args.out, log=lambda m: print(m, flush=True))


if __name__ == "__main__":
    main()

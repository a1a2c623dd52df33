"""The `jaxbrace` command line (also `python -m jaxbrace`): one command per job.

Every command takes the same flags: `--out DIR` is the root of the results tree (each
command writes its own subfolder of it), `--config DIR` a folder of TOML files that
override the packaged defaults (`brace.toml`, `torso.toml`, `controller.toml`,
`scenario.toml`, `sensors.toml`, `tuning.toml`; see `jb.config_paths`), `--devices N` the number of XLA
CPU devices that patient batches are split over (default: one per core), `--compile-cache DIR`
the folder where compiled programs are kept for the next run (`off`: none; not for `bench`,
which measures compilation, nor for jobs of several processes); `--quick` and
`--seed` where a smaller run or a seed makes sense. Numbers are checked when parsed.
"""

import argparse
import importlib.metadata
import sys
from pathlib import Path

# name -> (one-line help, writes to, takes --quick, takes --seed)
COMMANDS = {
    "reproduce": ("the paper's Tables 4-5 and Figures 7-14 on the analytic model",
                  "OUT/reproduction/, OUT/REPRODUCTION.md", True, False),
    "hold": ("open-loop feedforward of the -12 mm move and its instability", "OUT/hold/", False, False),
    "twin": ("the MuJoCo/MJX twin: cross-check, FE torso, throughput", "OUT/mujoco/", True, False),
    "closed-loop": ("PIC and NPIC behind the measurement boundary on the FE torso; model mismatch",
                    "OUT/closed_loop/", True, False),
    "tune": ("gain tuning, Monte Carlo, sweeps, landscape, Pareto (a JOB of tuning/)", "OUT/tuning/",
             True, True),
    "bench": ("benchmark of the closed-loop rollout against its peers", "OUT/bench/", True, False),
    "mc": ("Monte Carlo over patients, streamed in chunks (resumable; one process or many)",
           "OUT/mc/CONTROLLER/", True, True),
    "sweep": ("a grid or Sobol / Latin-hypercube design over named parameters, streamed in chunks",
              "OUT/sweep/NAME/", True, False),
    "scaling": ("strong and weak scaling of `jaxbrace mc` over devices and processes; one big streamed job",
                "OUT/bench/scaling.json, OUT/bench/scaling.png", True, False),
    "reliability": ("probes of inputs, status, safety monitor, faults, tuning and kill-and-resume",
                    "OUT/reliability.md, OUT/reliability/", True, False),
    "patient": ("patient identification and per-patient feedforward control (a JOB)", "OUT/patient/",
                True, True),
}
STREAMED = ("mc", "sweep")  # the commands that join a multi-process job

PATIENT_JOBS = ("design", "identify", "control", "mc", "fe", "tune", "report", "all")


def _version() -> str:
    try:
        return importlib.metadata.version("jaxbrace")
    except importlib.metadata.PackageNotFoundError:  # run from a checkout without install
        return "unknown (not installed)"


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def nonnegative_int(text: str) -> int:
    """argparse type: an integer >= 0 (seeds)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text!r}") from None
    if not 0 <= value < 2**32:
        raise argparse.ArgumentTypeError(f"must be in [0, 2^32), got {value}")
    return value


def out_root(text: str) -> Path:
    """argparse type: a folder that exists or can be made (not a file)."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a file, not a folder")
    return path


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be finite and > 0, got {value}")
    return value


def coordinator(text: str) -> str:
    """argparse type: HOST:PORT."""
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return text


def _streamed_flags(p, name):
    p.add_argument("--controller", default="NPIC set 1",
                   help="PIC, 'NPIC set 1' (default), 'NPIC set 2' or 'NPIC tuned' (needs `jaxbrace tune tune`)")
    if name == "mc":
        p.add_argument("--patients", type=positive_int, default=None,
                       help="number of patients (default: tuning.toml's monte_carlo.n_patients)")
        p.add_argument("--move-s", type=positive_float, default=None, help="duration of the move (s)")
    else:
        p.add_argument("--name", default="sweep", help="the sweep's folder under OUT/sweep/")
        p.add_argument("--design-file", type=Path, default=None, help="TOML: design, points, seed, "
                       "[parameters] NAME = [lo, hi, n], slices = [[a, b]]")
        p.add_argument("--param", action="append", default=[], metavar="NAME=LO:HI[:N]",
                       help="a swept leaf, e.g. 'torso.stiffness[:,0]=1000:6000:5' (repeat)")
        p.add_argument("--design", choices=("grid", "sobol", "lhs"), default=None, help="default: grid")
        p.add_argument("--points", type=positive_int, default=None, help="sobol / lhs: number of points")
        p.add_argument("--design-seed", type=nonnegative_int, default=None, help="sobol / lhs seed")
        p.add_argument("--slice", action="append", default=[], metavar="A,B",
                       help="draw the 2-D slice of parameters A x B (repeat)")
    p.add_argument("--chunk", type=positive_int, default=None,
                   help="rows per chunk file (default: tuning.toml's monte_carlo.chunk)")
    p.add_argument("--steps", type=positive_int, default=None, help="horizon in steps (default: tuning.toml)")
    p.add_argument("--device-batch", type=positive_int, default=None,
                   help="rows per device per call (default: tuning.toml's monte_carlo.device_batch; "
                        "rows are bit-identical across layouts for one value)")
    p.add_argument("--resume", action="store_true", help="continue from the finished chunks")
    p.add_argument("--coordinator", type=coordinator, default=None,
                   help="HOST:PORT of process 0 (jax.distributed; or JAX_COORDINATOR_ADDRESS, or SLURM's)")
    p.add_argument("--num-processes", type=positive_int, default=None, help="processes of the job")
    p.add_argument("--process-id", type=nonnegative_int, default=None, help="this process, 0 .. N-1")
    p.add_argument("--part", type=nonnegative_int, default=None,
                   help="independent worker K of --parts N (chunks k %% N == K; default: SLURM_ARRAY_TASK_ID)")
    p.add_argument("--parts", type=positive_int, default=None, help="number of independent workers")


def config_dir(text: str) -> Path:
    path = Path(text)
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is not a folder of TOML files")
    return path


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxbrace", description=__doc__.split("\n\n")[0],
        epilog="Run `jaxbrace COMMAND --help` for a command's options.")
    parser.add_argument("--version", action="version", version=f"jaxbrace {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (text, writes, quick, seed) in COMMANDS.items():
        p = sub.add_parser(name, help=f"{text} ({writes})", description=f"{text}. Writes {writes}.")
        if name == "tune":
            from tuning.jobs import JOBS

            p.add_argument("job", choices=JOBS + ("all",), help="which tuning job; `all` runs every one "
                           "in order and writes REPORT.md")
            p.add_argument("--resume", action="store_true", help="tune: continue from the checkpoint")
            p.add_argument("--patients", type=positive_int, default=None,
                           help="mc: number of patients (default: tuning.toml)")
        if name in STREAMED:
            _streamed_flags(p, name)
        if name == "scaling":
            p.add_argument("--patients", type=positive_int, default=None,
                           help="patients of the big streamed job (default 100,000; --quick 400)")
        if name == "patient":
            p.add_argument("job", nargs="?", default="all", choices=PATIENT_JOBS,
                           help="design | identify | control | mc (each runs the steps before it too) | "
                           "fe | tune (the per-patient tuning stage alone, on an existing summary) | report | all (= mc + "
                           "tune; the default)")
            p.add_argument("--resume", action="store_true", help="keep the identification and 2 N "
                           "control results of summary.json, run the later stages")
        p.add_argument("--out", type=out_root, default=Path("results"),
                       help="root of the results tree (default: ./results)")
        p.add_argument("--config", type=config_dir, default=None,
                       help="folder of TOML files overriding the packaged configs")
        p.add_argument("--devices", type=positive_int, default=None,
                       help="XLA CPU devices to split patient batches over (default: one per core)")
        if name not in ("bench", "scaling"):  # bench measures compilation; scaling runs many processes
            p.add_argument("--compile-cache", default=None, metavar="DIR",
                           help="folder of compiled programs kept between runs, or 'off' (default: "
                           "$JAXBRACE_COMPILE_CACHE, else ~/.cache/jaxbrace/xla)")
        if quick:
            p.add_argument("--quick", action="store_true", help="a smaller, faster run")
        if seed:
            p.add_argument("--seed", type=nonnegative_int, default=None,
                           help="patient-sampling seed (default: the config's)")
    return parser


def _log(message: str):
    print(message, flush=True)


def run(args) -> int:
    import jaxbrace as jb

    jb.use_fast_compile()  # off unless $JAXBRACE_FAST_COMPILE=on; before any JAX computation
    if args.command in STREAMED:  # join the other processes (if any) before any JAX computation
        try:
            _, n_processes = jb.init_distributed(args.coordinator, args.num_processes, args.process_id,
                                                 cpu_devices=args.devices)
        except ValueError as err:  # flags given in part
            raise jb.ConfigError(str(err)) from None
        if n_processes == 1:  # several processes would write the same cache entries at once
            jb.use_compile_cache(args.compile_cache)
        from tuning.stream import run_command

        return run_command(args, log=_log)
    if args.command == "scaling":
        from .scaling import run_scaling

        run_scaling(args.out, quick=args.quick, big_patients=args.patients, log=_log)
        return 0
    jb.use_cpu_devices(args.devices)  # before any JAX computation
    if args.command != "bench":  # a second run loads its programs instead of compiling them
        jb.use_compile_cache(args.compile_cache)
    if args.command == "reproduce":
        from .reproduce import run_reproduce

        run_reproduce(args.out, config_dir=args.config, quick=args.quick, log=_log)
    elif args.command == "hold":
        from .hold import run_hold

        run_hold(args.out, config_dir=args.config)
    elif args.command == "twin":
        from .twin_report import run_twin

        run_twin(args.out, config_dir=args.config, quick=args.quick, log=_log)
    elif args.command == "closed-loop":
        from .closed_loop import run_closed_loop

        run_closed_loop(args.out, config_dir=args.config, quick=args.quick, log=_log)
    elif args.command == "bench":
        from .bench import run_bench

        run_bench(args.out, quick=args.quick, devices=args.devices, log=_log)
    elif args.command == "reliability":
        from .reliability import run_reliability

        run_reliability(args.out, quick=args.quick, log=_log,
                        argv=[f"--out {args.out}"] + (["--quick"] if args.quick else []))
    elif args.command == "patient":
        from .patient import run_patient

        run_patient(args.job, out_root=args.out, config_dir=args.config, quick=args.quick, seed=args.seed,
                    log=_log, resume=args.resume)
    elif args.command == "tune":
        from tuning.cli import run_jobs

        return run_jobs(args.job, out_root=args.out, config_dir=args.config, quick=args.quick,
                        seed=args.seed, resume=args.resume, patients=args.patients)
    return 0


def command_main(command: str):
    """`main(argv)` of an experiment module (`python -m jaxbrace.experiments.X`): the same
    as `jaxbrace COMMAND`, flags and checks included."""
    def module_main(argv=None) -> int:
        return main([command, *(sys.argv[1:] if argv is None else argv)])
    return module_main


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    import jaxbrace as jb

    from .files import JobError

    try:
        return run(args)
    except (jb.ConfigError, JobError) as err:  # a bad input: one line, no traceback
        print(f"jaxbrace {args.command}: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

"""Streamed Monte Carlo and sweeps: `jaxbrace mc` and `jaxbrace sweep`.

Both run rows (patients, design points) through one BatchEvaluator in fixed chunks,
written as they finish by `jaxbrace.experiments.streaming` (resumable, one process or
many: see that module). A row is made from its index alone: patient i from
fold_in(key(seed), i) (`monte_carlo.sample_torsos_at`), design point i from the i-th
row of a grid or of a Sobol / Latin-hypercube design drawn whole from its seed. Named
parameter leaves are dotted paths into SimParams with an optional index, e.g.
`torso.stiffness[:,0]` (x stiffness of every ring), `controller.k1`,
`reference.move_duration`; a value is set on every entry the index selects.
"""

import hashlib
import itertools
import re
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import jaxbrace as jb
from jaxbrace.experiments.files import JobError, write_json
from jaxbrace.experiments.progress import Progress
from jaxbrace.experiments.streaming import ChunkStore, run_chunks, summarise

from . import jobs as J
from . import monte_carlo
from . import objective as O

DESIGNS = ("grid", "sobol", "lhs")
_NAME = re.compile(r"^([a-z_][a-z0-9_]*(?:\.[a-z_][a-z0-9_]*)*)(\[[0-9:, -]*\])?$")


def slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")


def columns(loss, terms, metrics) -> dict:
    """Per-row outputs as named columns: loss, terms.*, metrics.* (rings kept)."""
    out = {"loss": loss, **{f"terms.{k}": v for k, v in terms.items()}}
    out.update({f"metrics.{k}": v for k, v in metrics._asdict().items()})
    return out


def _store_fingerprint(ctx, base, job: str, n: int, chunk: int) -> str:
    """Config (seeds included), every leaf of the parameters used (gains, move), the job,
    the code, the size and the chunking."""
    return hashlib.sha256(f"{J.fingerprint(ctx.cfg, base, job)}|n={n}|chunk={chunk}".encode()).hexdigest()


def _controller(ctx, name: str):
    ctrls = ctx.controllers(tuned=None)
    if name not in ctrls:
        if name == "NPIC tuned":
            ctx.tuned_ctrl()  # MissingPrerequisite naming `jaxbrace tune tune`
        raise JobError(f"--controller {name!r}: expected one of {sorted(ctrls) + ['NPIC tuned']}")
    return ctrls[name]


def _base(ctx, move_s):
    if move_s is None:
        return ctx.base
    ref = ctx.base.reference._replace(move_duration=jnp.asarray(float(move_s)))
    return ctx.base._replace(reference=ref)


def _evaluator(scenario, cfg, device_batch):
    return O.BatchEvaluator(scenario, cfg, int(device_batch) * len(jax.devices()))


def _batching(cfg, n, chunk, device_batch, log) -> tuple[int, int]:
    """(rows per chunk file, rows per device per call): the arguments, else the config's
    [monte_carlo] chunk and device_batch. Every call computes device_batch x devices rows
    (so a row's bits do not depend on the layout), a chunk's last call padded: says so
    when the padding adds a quarter or more to the rollouts."""
    chunk = int(chunk or cfg["monte_carlo"]["chunk"])
    device_batch = int(device_batch or cfg["monte_carlo"]["device_batch"])
    per_call = device_batch * len(jax.devices())
    rows = [min(chunk, n - s) for s in range(0, n, chunk)]
    computed = sum(-(-r // per_call) * per_call for r in rows)
    if computed >= 1.25 * n:
        log(f"note: every call computes {per_call} rows (--device-batch {device_batch} x "
            f"{len(jax.devices())} device(s)), so {n} row(s) in chunks of {chunk} cost {computed} "
            f"rollouts; a --chunk that is a multiple of {per_call}, or a smaller --device-batch, "
            "wastes less")
    return chunk, device_batch


def _run(store, make_batch, ev, device_batch, resume, part, parts, log, what, index_columns=None):
    bar = Progress(store.n, what, "row") if jax.process_index() == 0 else None
    res = run_chunks(store, make_batch, lambda b: columns(*ev.evaluate_chunk(b)), device_batch=device_batch,
                     resume=resume, part=part, parts=parts, index_columns=index_columns,
                     on_chunk=(lambda k, r: bar.update(r)) if bar else None)
    if bar is not None:
        bar.close()
    log(f"{what}: {res['chunks_computed']} chunk(s) computed, {res['chunks_before']} found finished, "
        f"{res['seconds']:.1f} s on {res['devices']} device(s) in {res['processes']} process(es)")
    return res


def _finish(store, res, extra: dict, log) -> dict | None:
    """summary.json from the chunk files once every chunk is there (process 0)."""
    if jax.process_index() != 0:
        return None
    left = store.n_chunks - len(store.finished())
    if left:
        log(f"{left} chunk(s) of {store.n_chunks} not finished yet (other workers): no summary")
        return None
    summary = dict(extra, fingerprint=store.fingerprint, n=store.n, chunk=store.chunk,
                   n_chunks=store.n_chunks, last_run=res, statistics=summarise(store))
    write_json(store.folder / "summary.json", summary)
    return summary


def run_mc(ctx, out: Path, controller="NPIC set 1", n=None, chunk=None, n_steps=None, move_s=None,
           resume=False, part=0, parts=1, device_batch=None, log=print) -> dict | None:
    """Monte Carlo over n patients for one controller, streamed into OUT/mc/<controller>/.
    chunk, device_batch: None for the config's [monte_carlo] values (`_batching`)."""
    kind, ctrl = _controller(ctx, controller)
    n = int(n or ctx.cfg["monte_carlo"]["n_patients"])
    chunk, device_batch = _batching(ctx.cfg, n, chunk, device_batch, log)
    scenario = ctx.scenario(kind)._replace(n_steps=int(n_steps or ctx.cfg["scenario"]["n_steps"]))
    base = _base(ctx, move_s)._replace(controller=ctrl)
    job = f"mc-stream|{controller}|{scenario}|{move_s}|device_batch={device_batch}"
    store = ChunkStore(Path(out) / "mc" / slug(controller), _store_fingerprint(ctx, base, job, n, chunk), n,
                       chunk, meta=dict(job="mc", controller=controller, seed=ctx.cfg["patients"]["seed"],
                                 n_steps=scenario.n_steps, device_batch=device_batch,
                                 scenario=scenario._asdict()))
    ev = _evaluator(scenario, ctx.cfg, device_batch)

    def make_batch(idx):
        torsos = monte_carlo.sample_torsos_at(base.torso, idx, ctx.cfg)
        return monte_carlo.patient_params(base, torsos)

    def torso_columns(idx):  # the sampled x parameters beside the outputs (padded: one compile)
        t = monte_carlo.sample_torsos_at(base.torso, np.resize(idx, chunk), ctx.cfg)
        return {f"torso.{k}_x": np.asarray(getattr(t, k)[:len(idx), :, 0]) for k in ("stiffness", "damping", "mass")}

    res = _run(store, make_batch, ev, device_batch, resume, part, parts, log, f"MC {controller}",
               torso_columns)
    return _finish(store, res, dict(job="mc", controller=controller, seed=ctx.cfg["patients"]["seed"],
                                    n_steps=scenario.n_steps, device_batch=device_batch), log)


# ---------------------------------------------------------------------------- sweeps


def parse_param(text: str) -> tuple[str, list]:
    """'NAME=LO:HI[:N]' -> (NAME, [LO, HI] or [LO, HI, N])."""
    name, _, rng = text.partition("=")
    try:
        vals = [float(v) for v in rng.split(":")]
    except ValueError:
        vals = []
    if len(vals) not in (2, 3) or (len(vals) == 3 and (vals[2] < 1 or vals[2] != int(vals[2]))):
        raise jb.ConfigError(f"--param {text!r}: expected NAME=LO:HI or NAME=LO:HI:N (N whole, >= 1)")
    return name.strip(), vals[:2] + ([int(vals[2])] if len(vals) == 3 else [])


def _leaf_setter(name: str, source: str):
    """(params, value) -> params with the leaf `name` (see module doc) set to value."""
    m = _NAME.match(name.replace(" ", ""))
    if not m:
        raise jb.ConfigError(f"{source}: parameter {name!r}: expected a dotted path with an optional "
                             "[index], e.g. torso.stiffness[:,0]")
    path, index = m.group(1).split("."), m.group(2)
    idx = ()
    if index:
        for part in index[1:-1].split(","):
            if ":" in part:
                a = [int(x) if x.strip() else None for x in part.split(":")]
                idx += (slice(*a),)
            else:
                idx += (int(part),)

    def get(tree, p):
        for i, attr in enumerate(p):
            if not hasattr(tree, "_fields") or attr not in tree._fields:
                fields = getattr(tree, "_fields", ())
                raise jb.ConfigError(f"{source}: parameter {name!r}: {'.'.join(p[:i + 1])} is not a field "
                                     f"(fields there: {', '.join(fields) or 'none'})")
            tree = getattr(tree, attr)
        return tree

    def set_(params, value):
        def rec(tree, p):
            if not p:
                leaf = jnp.asarray(tree, jnp.float64)
                return leaf.at[idx].set(value) if idx else jnp.full(leaf.shape, value)
            return tree._replace(**{p[0]: rec(getattr(tree, p[0]), p[1:])})
        return rec(params, path)

    set_.check = lambda params: jnp.asarray(get(params, path))[idx] if idx else get(params, path)
    return set_


def load_design(path=None, params=(), design=None, points=None, seed=None, slices=()) -> dict:
    """The sweep design from a TOML file and/or the command line (the command line wins):
    {design, points, seed, parameters: name -> [lo, hi(, n)], slices: [[a, b], ...]}."""
    d = dict(design="grid", points=None, seed=0, parameters={}, slices=[], controller=None)
    src = str(path) if path else "command line"
    if path is not None:
        try:
            raw = tomllib.loads(Path(path).read_text())
        except (OSError, tomllib.TOMLDecodeError) as err:
            raise jb.ConfigError(f"{path}: {err}") from None
        unknown = set(raw) - {"design", "points", "seed", "parameters", "slices", "controller"}
        if unknown:
            raise jb.ConfigError(f"{path}: unknown key(s) {sorted(unknown)}")
        d.update(raw)
    for text in params:
        name, vals = parse_param(text)
        d["parameters"][name] = vals
    d["design"] = design or d["design"]
    d["points"] = points if points is not None else d["points"]
    d["seed"] = seed if seed is not None else d["seed"]
    d["slices"] = [list(s) for s in d["slices"]] + [_split_top(s) for s in slices]
    if d["design"] not in DESIGNS:
        raise jb.ConfigError(f"{src}: design {d['design']!r}: expected one of {DESIGNS}")
    if not d["parameters"]:
        raise jb.ConfigError(f"{src}: no parameters (give [parameters] or --param NAME=LO:HI:N)")
    for name, v in d["parameters"].items():
        if not isinstance(v, list) or len(v) not in (2, 3) or not float(v[0]) < float(v[1]):
            raise jb.ConfigError(f"{src}: parameters.{name}: expected [lo, hi] or [lo, hi, n], got {v!r}")
        if d["design"] == "grid" and len(v) != 3:
            raise jb.ConfigError(f"{src}: parameters.{name}: a grid needs [lo, hi, n]")
    if d["design"] != "grid" and not d["points"]:
        raise jb.ConfigError(f"{src}: design {d['design']!r} needs points (--points N)")
    for s in d["slices"]:
        if len(s) != 2 or any(a not in d["parameters"] for a in s) or s[0] == s[1]:
            raise jb.ConfigError(f"{src}: slice {s!r}: expected two different parameter names of the design")
    return d


def _split_top(text: str) -> list[str]:
    """'A,B' split at commas outside brackets ('torso.stiffness[:,0],controller.k1')."""
    parts, depth, cur = [], 0, ""
    for ch in text:
        depth += (ch == "[") - (ch == "]")
        if ch == "," and depth == 0:
            parts.append(cur.strip())
            cur = ""
        else:
            cur += ch
    return parts + [cur.strip()]


def design_points(d: dict) -> np.ndarray:
    """(n, n_params) values; a grid in row-major order (first parameter slowest)."""
    names = list(d["parameters"])
    if d["design"] == "grid":
        axes = [np.linspace(*map(float, d["parameters"][k][:2]), int(d["parameters"][k][2])) for k in names]
        return np.array(list(itertools.product(*axes)), float).reshape(-1, len(names))
    from scipy.stats import qmc

    sampler = (qmc.Sobol(len(names), scramble=True, seed=int(d["seed"])) if d["design"] == "sobol"
               else qmc.LatinHypercube(len(names), seed=int(d["seed"])))
    unit = sampler.random(int(d["points"]))
    lo = np.array([float(d["parameters"][k][0]) for k in names])
    hi = np.array([float(d["parameters"][k][1]) for k in names])
    return lo + unit * (hi - lo)


def run_sweep(ctx, out: Path, d: dict, name="sweep", controller="NPIC set 1", chunk=None, n_steps=None,
              resume=False, part=0, parts=1, device_batch=None, log=print) -> dict | None:
    """A design over named leaves, streamed into OUT/sweep/<name>/ (columns design.*, loss,
    terms.*, metrics.*). chunk, device_batch: None for the config's [monte_carlo] values."""
    kind, ctrl = _controller(ctx, d.get("controller") or controller)
    names = list(d["parameters"])
    setters = [_leaf_setter(k, "sweep") for k in names]
    base = ctx.base._replace(controller=ctrl)
    for s in setters:
        s.check(base)  # a wrong path fails here, with its name
    pts = design_points(d)
    n = len(pts)
    chunk, device_batch = _batching(ctx.cfg, n, chunk, device_batch, log)
    scenario = ctx.scenario(kind)._replace(n_steps=int(n_steps or ctx.cfg["scenario"]["n_steps"]))
    job = f"sweep|{controller}|{scenario}|{sorted(d.items(), key=str)}|device_batch={device_batch}"
    store = ChunkStore(Path(out) / "sweep" / slug(name), _store_fingerprint(ctx, base, job, n, chunk), n,
                       chunk, meta=dict(job="sweep", controller=controller, design=d, names=names,
                                 device_batch=device_batch))
    ev = _evaluator(scenario, ctx.cfg, device_batch)

    @jax.jit
    def points_params(values):
        def one(v):
            p = base
            for j, s in enumerate(setters):
                p = s(p, v[j])
            return p
        return jax.vmap(one)(values)

    def make_batch(idx):
        return points_params(jnp.asarray(pts[idx]))

    res = _run(store, make_batch, ev, device_batch, resume, part, parts, log, f"sweep {name}",
               index_columns=lambda idx: {f"design.{k}": pts[idx, j] for j, k in enumerate(names)})
    summary = _finish(store, res, dict(job="sweep", design=d, names=names, controller=controller), log)
    if summary is not None:
        from .stream_report import plot_slices

        summary["figures"] = plot_slices(store, d, pts)
        write_json(store.folder / "summary.json", summary)
    return summary


# ---------------------------------------------------------------------------- command line

QUICK = dict(patients=40, steps=500, device_batch=20)  # --quick: 40 rows, one or two calls


def _part(args) -> tuple[int, int]:
    """(part, parts): the flags, else a SLURM job array's task, else (0, 1)."""
    import os

    env = os.environ
    parts, part = args.parts, args.part
    if parts is None and "SLURM_ARRAY_TASK_COUNT" in env:
        parts = int(env["SLURM_ARRAY_TASK_COUNT"])
        part = int(env["SLURM_ARRAY_TASK_ID"]) - int(env.get("SLURM_ARRAY_TASK_MIN", "0"))
    parts, part = int(parts or 1), int(part or 0)
    if not 0 <= part < parts:
        raise jb.ConfigError(f"--part {part}: must be in [0, --parts {parts})")
    return part, parts


def run_command(args, log=print) -> int:
    """`jaxbrace mc` / `jaxbrace sweep` after the CLI has parsed and joined the processes."""
    from . import config as C
    from .cli import _read_summary

    paths = jb.config_paths(args.config)
    cfg = C.load(paths["tuning"])
    if getattr(args, "seed", None) is not None:
        cfg = C.with_overrides(cfg, patients=dict(seed=int(args.seed)))
    tuning_out = Path(args.out) / "tuning"
    summary = _read_summary(tuning_out / "summary.json") if jax.process_index() == 0 else {}
    ctx = J.Context(cfg, tuning_out, summary, args.config)
    part, parts = _part(args)
    steps = args.steps or (QUICK["steps"] if args.quick else None)
    device_batch = args.device_batch or (QUICK["device_batch"] if args.quick else None)
    if args.command == "mc":
        n = args.patients or (QUICK["patients"] if args.quick else None)
        run_mc(ctx, args.out, args.controller, n, args.chunk, steps, args.move_s, args.resume, part, parts,
               device_batch, log)
    else:
        d = load_design(args.design_file, args.param, args.design, args.points, args.design_seed, args.slice)
        run_sweep(ctx, args.out, d, args.name, args.controller, args.chunk, steps, args.resume, part, parts,
                  device_batch, log)
    return 0

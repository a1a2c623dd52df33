"""Run the tutorials and render each as a documentation page with its output and figures.

A tutorial is a plain Python script in the percent format (`docs/tutorials/NN_name.py`):
`# %% [markdown]` starts a cell of markdown written as `# ` comments, `# %%` a cell of
code. This script runs the cells in order in one namespace (matplotlib without a
display), and writes `NN_name.md` beside it: the markdown, each code cell, what it
printed and the figures it left open (saved as small PNGs in `figures/`).

    python docs/render_tutorials.py                  # every tutorial, pages into docs/tutorials/
    python docs/render_tutorials.py 01_simulate      # one
    python docs/render_tutorials.py --out DIR        # pages and figures elsewhere (the tests)

A tutorial that raises stops the rendering with its traceback: a page is only ever
written from a run that worked. The slow test suite runs every tutorial this way.
"""

import argparse
import contextlib
import io
import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent / "tutorials"


def cells(source: str):
    """[(kind, text)] of a percent-format script; kind is 'markdown' or 'code'."""
    out, kind, lines = [], None, []

    def flush():
        text = "\n".join(lines).strip("\n")
        if kind is not None and text.strip():
            out.append((kind, text))

    for line in source.splitlines():
        if line.startswith("# %%"):
            flush()
            kind, lines = ("markdown" if "[markdown]" in line else "code"), []
        elif kind == "markdown":
            lines.append(line[2:] if line.startswith("# ") else line.lstrip("#"))
        elif kind is not None:
            lines.append(line)
    flush()
    return out


def render(script: Path, out_dir: Path, dpi: int = 72) -> Path:
    """Run one tutorial; write OUT_DIR/<stem>.md and OUT_DIR/figures/<stem>_<n>.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figures = out_dir / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    namespace = {"__name__": "__main__", "__file__": str(script)}
    page, n_fig = [], 0
    t0 = time.perf_counter()
    for kind, text in cells(script.read_text()):
        if kind == "markdown":
            page += [text, ""]
            continue
        page += ["```python", text, "```", ""]
        printed = io.StringIO()
        with contextlib.redirect_stdout(printed):
            exec(compile(text, str(script), "exec"), namespace)
        # mujoco-mjx prints a notice when its optional warp backend is missing: not output
        text_out = "\n".join(l for l in printed.getvalue().splitlines()
                              if not l.startswith(("Failed to import warp", "Failed to import mujoco_warp")))
        if text_out.strip():
            page += ["```text", text_out.rstrip(), "```", ""]
        for num in plt.get_fignums():
            n_fig += 1
            name = f"{script.stem}_{n_fig}.png"
            plt.figure(num).savefig(figures / name, dpi=dpi, bbox_inches="tight")
            page += [f"![figure {n_fig}](figures/{name})", ""]
        plt.close("all")
    seconds = time.perf_counter() - t0
    page += [f"*Rendered by `python docs/render_tutorials.py {script.stem}` "
             f"({seconds:.0f} s on the machine that built these pages).*", ""]
    target = out_dir / f"{script.stem}.md"
    tmp = target.with_suffix(".md.tmp")
    tmp.write_text("\n".join(page))
    os.replace(tmp, target)
    return target


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("names", nargs="*", help="tutorial stems (default: all)")
    parser.add_argument("--out", type=Path, default=HERE, help="where the pages go (default: docs/tutorials)")
    args = parser.parse_args(argv)
    scripts = sorted(HERE.glob("[0-9][0-9]_*.py"))
    if args.names:
        known = {s.stem: s for s in scripts}
        unknown = [n for n in args.names if n not in known]
        if unknown:
            parser.error(f"unknown tutorial(s) {unknown}; known: {sorted(known)}")
        scripts = [known[n] for n in args.names]
    if len(scripts) > 1:  # each in a fresh process: JAX's device split is set before it starts
        import subprocess

        for script in scripts:
            result = subprocess.run([sys.executable, __file__, script.stem, "--out", str(args.out)])
            if result.returncode:
                return result.returncode
        return 0
    print(f"{scripts[0].stem} ...", file=sys.stderr, flush=True)
    print(render(scripts[0], args.out), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

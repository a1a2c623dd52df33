"""MkDocs hooks: fill the generated parts of the pages at build time, so they never rot.

- `<!-- cli-help: COMMAND -->` becomes the `jaxbrace COMMAND --help` text of the parser
  (`jaxbrace/experiments/cli.py`), and every command must have a page `commands/COMMAND.md`;
- `<!-- verdicts -->` becomes the table of the paper's claims and the reproduction's
  computed verdicts, read from `results/reproduction/summary.json`.
"""

import json
import os
from pathlib import Path

from mkdocs.exceptions import PluginError

ROOT = Path(__file__).resolve().parent.parent


def _commands():
    from jaxbrace.experiments.cli import COMMANDS

    return COMMANDS


def _help_text(command: str) -> str:
    from jaxbrace.experiments.cli import build_parser

    os.environ["COLUMNS"] = "88"  # argparse wraps to the terminal; a fixed width is reproducible
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")  # the subparsers action
    if command not in sub.choices:
        raise PluginError(f"docs: cli-help for unknown command {command!r}")
    return sub.choices[command].format_help().strip()


def _verdict_table() -> str:
    path = ROOT / "results" / "reproduction" / "summary.json"
    verdicts = json.loads(path.read_text())["verdicts"]
    rows = ["| the paper's claim | our verdict | why (from the run) |", "|---|---|---|"]
    for v in verdicts:
        why = v["why"].replace("|", "\\|")
        rows.append(f"| {v['claim']} | **{v['verdict']}** | {why} |")
    return "\n".join(rows)


def on_files(files, config):
    missing = [c for c in _commands() if files.get_file_from_path(f"commands/{c}.md") is None]
    if missing:
        raise PluginError(f"docs: no page for the command(s) {missing} (add docs/commands/NAME.md)")
    return files


def on_page_markdown(markdown, page, config, files):
    out = []
    for line in markdown.splitlines():
        stripped = line.strip()
        if stripped.startswith("<!-- cli-help:") and stripped.endswith("-->"):
            command = stripped[len("<!-- cli-help:"):-3].strip()
            out += ["```text", _help_text(command), "```"]
        elif stripped == "<!-- verdicts -->":
            out.append(_verdict_table())
        else:
            out.append(line)
    return "\n".join(out) + "\n"

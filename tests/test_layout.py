"""The house rules of the layout: the library has no import cycles, experiment and
report code uses only the public API, and every command takes the common flags."""

import ast
from pathlib import Path

import pytest

import jaxbrace
from jaxbrace.experiments.cli import COMMANDS, build_parser

PACKAGE = Path(jaxbrace.__file__).parent


def _imports(path: Path, package: str) -> set:
    """Absolute names of the modules a file imports (anywhere in it), relative ones resolved."""
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module
            out.add(name)
            out.update(f"{name}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


def test_library_modules_import_no_cycle():
    modules = {p.stem: p for p in PACKAGE.glob("_*.py") if p.stem != "__init__"}
    graph = {m: {n.split(".")[1] for n in _imports(p, "jaxbrace") if n.startswith("jaxbrace._")
                 and n.split(".")[1] in modules and n.count(".") >= 1} - {m}
             for m, p in modules.items()}
    done, stack = set(), []

    def visit(m):
        if m in stack:
            raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(m):] + [m]))
        if m in done:
            return
        stack.append(m)
        for n in sorted(graph[m]):
            visit(n)
        stack.pop()
        done.add(m)

    for m in sorted(graph):
        visit(m)


@pytest.mark.parametrize("path", sorted((PACKAGE / "experiments").rglob("*.py")), ids=lambda p: p.name)
def test_experiment_code_uses_only_the_public_api(path):
    package = "jaxbrace.experiments" + ("".join(f".{x}" for x in path.relative_to(PACKAGE / "experiments").parts[:-1]))
    private = sorted(n for n in _imports(path, package)
                     if n.startswith("jaxbrace._") or n.startswith("jaxbrace.twin._"))
    assert not private, f"{path.name} imports private modules: {private}"


@pytest.mark.parametrize("command", list(COMMANDS))
def test_every_command_takes_out_config_devices(command):
    parser = build_parser()
    argv = [command] + (["all"] if command == "tune" else [])
    args = parser.parse_args(argv + ["--out", "somewhere", "--devices", "2"])
    assert str(args.out) == "somewhere" and args.devices == 2 and args.config is None


@pytest.mark.parametrize("job, first", [("pareto", "jaxbrace tune landscape"), ("report", "jaxbrace tune all"),
                                        ("mc", "jaxbrace tune tune")])
def test_a_missing_prerequisite_is_one_line_naming_the_command(job, first, tmp_path, capsys):
    from jaxbrace.experiments.cli import main

    assert main(["tune", job, "--out", str(tmp_path), "--devices", "2"]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("jaxbrace tune:")]
    assert len(errors) == 1 and f"`{first}`" in errors[0], errors


def test_out_pointing_at_a_file_is_a_usage_error(tmp_path, capsys):
    target = tmp_path / "file.txt"
    target.write_text("x")
    with pytest.raises(SystemExit) as exit_:
        build_parser().parse_args(["reproduce", "--out", str(target)])
    assert exit_.value.code == 2 and "is a file" in capsys.readouterr().err


def test_result_files_get_the_permissions_open_would_give(tmp_path):
    """Atomic writes go through a temp file (mkstemp makes it 0600); the result must not
    stay readable by its owner only."""
    import os
    import stat

    from jaxbrace.experiments.files import write_json

    mask = os.umask(0)
    os.umask(mask)
    path = tmp_path / "summary.json"
    write_json(path, {"a": 1})
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~mask

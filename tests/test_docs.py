"""The documentation cannot rot: every public name is documented and listed in the API
pages, every command has a page, the tutorials parse (and, in the slow suite, run end to
end), and the site builds with no warning when MkDocs is installed."""

import importlib.util
import inspect
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import jaxbrace as jb
import jaxbrace.twin as twin

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"


def _public(module):
    return [n for n in dir(module) if not n.startswith("_") and not inspect.ismodule(getattr(module, n))]


def _api_text():
    return "\n".join(p.read_text() for p in (DOCS / "api").glob("*.md"))


@pytest.mark.parametrize("module", [jb, twin], ids=["jaxbrace", "jaxbrace.twin"])
def test_every_public_function_and_class_has_a_docstring(module):
    missing = []
    for name in _public(module):
        obj = getattr(module, name)
        if not (inspect.isclass(obj) or callable(obj)):
            continue  # constants are described on their API page
        doc = inspect.getdoc(obj) or ""
        generated = re.match(rf"{re.escape(getattr(obj, '__name__', name))}\(", doc)  # NamedTuple's own
        if not doc.strip() or generated:
            missing.append(name)
    assert not missing, f"public names without a docstring: {missing}"


def test_every_public_name_is_on_an_api_page():
    text = _api_text()
    missing = [f"jaxbrace.{n}" for n in _public(jb) if not re.search(rf"\b{n}\b", text)]
    missing += [f"jaxbrace.twin.{n}" for n in _public(twin) if f"jaxbrace.twin.{n}" not in text]
    assert not missing, f"add to docs/api/*.md: {missing}"


def test_every_command_has_a_page():
    from jaxbrace.experiments.cli import COMMANDS

    missing = [c for c in COMMANDS if not (DOCS / "commands" / f"{c}.md").exists()]
    assert not missing
    nav = (ROOT / "mkdocs.yml").read_text()
    assert all(f"commands/{c}.md" in nav for c in COMMANDS)


def _renderer():
    spec = importlib.util.spec_from_file_location("render_tutorials", DOCS / "render_tutorials.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_tutorial_cells_parse():
    render = _renderer()
    cells = render.cells("# %% [markdown]\n# # Title\n# text\n\n# %%\nx = 1\n\n# %%\nprint(x)\n")
    assert cells == [("markdown", "# Title\ntext"), ("code", "x = 1"), ("code", "print(x)")]
    scripts = sorted((DOCS / "tutorials").glob("[0-9][0-9]_*.py"))
    assert scripts
    for script in scripts:  # every tutorial has its rendered page in the nav
        kinds = [k for k, _ in render.cells(script.read_text())]
        assert kinds[0] == "markdown" and "code" in kinds, script.name
        assert (script.with_suffix(".md")).exists(), f"run python docs/render_tutorials.py {script.stem}"
        assert f"tutorials/{script.stem}.md" in (ROOT / "mkdocs.yml").read_text()


@pytest.mark.slow
@pytest.mark.parametrize("stem", sorted(p.stem for p in (DOCS / "tutorials").glob("[0-9][0-9]_*.py")))
def test_tutorial_runs_end_to_end(stem, tmp_path):
    """Each tutorial, run as the docs are rendered, in a fresh process (its own devices)."""
    result = subprocess.run([sys.executable, str(DOCS / "render_tutorials.py"), stem, "--out", str(tmp_path)],
                            capture_output=True, text=True, cwd=ROOT, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    page = (tmp_path / f"{stem}.md").read_text()
    assert "```python" in page


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("mkdocs") is None, reason="mkdocs not installed (pip install -e '.[docs]'); "
                    "CI builds the site in .ci/run")
def test_site_builds_strict(tmp_path):
    result = subprocess.run(["mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
                            capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]

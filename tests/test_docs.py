"""The documentation site: its python blocks run, its factor tables cannot drift, its strict build passes.

Convention for every page under docs/ (follow it when you write one):

* Every ```python fenced block is executed. The blocks of one page run in order, in one fresh
  subprocess (working directory: a temporary directory; MUJOCO_GL=egl), sharing one namespace:
  a page's blocks may build on each other, never on another page. So every python block must run
  as written, and quickly (seconds, not minutes: use small searches such as
  ``CEMConfig(n_plans=8, n_iterations=3)`` and say what the defaults would be).
* A python block made only of snippet includes (``--8<-- "path"`` lines) runs the included file:
  a file under examples/ that tests/test_examples.py already runs is skipped here (it is tested
  there, with small arguments); any other example must have small arguments in EXAMPLE_ARGS
  below and is run as a script; any other file is executed in place of the block.
* Other fences (bash, toml, text, ...) are not executed: use them for shell commands and output.
* The pages share one ``GALILAI_FIT_CACHE``: the same ``fit(dist, seed=...)`` on two pages is
  fitted once (the other page loads it, as a user's rerun would).

Tracebacks name the page and the line of the Markdown file.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import galilai_envs
from galilai_envs.factors import env_factor_specs

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = sorted(DOCS.rglob("*.md"))

#: Pages and env ids that need the optional manipulation extra (pybullet, gymnasium-robotics).
MANIPULATION_PAGES = {"environments/trifinger-push.md", "environments/fetch-push.md"}
MANIPULATION_IDS = {"GalilAI/TriFingerPush-v0", "GalilAI/FetchPush-v0"}
HAVE_MANIPULATION = all(importlib.util.find_spec(m) for m in ("pybullet", "gymnasium_robotics"))
needs_manipulation = pytest.mark.skipif(not HAVE_MANIPULATION, reason="the manipulation extra is not installed")

#: Examples included in a page but not run by tests/test_examples.py: script -> small arguments.
EXAMPLE_ARGS: dict[str, list[str]] = {}

FENCE = re.compile(r"^(?P<indent>[ \t]*)(?P<fence>`{3,}|~{3,})[ \t]*(?P<info>[^\n`]*)$")
SNIPPET = re.compile(r"""^\s*--8<--\s+(["'])(?P<path>[^"':]+)\1\s*$""")
PYTHON = {"python", "py", "python3"}

# Runs a page's blocks in one namespace; each block is compiled with the Markdown file as its
# file name and padded to its line there, so a traceback points into the page.
RUNNER = """
import json, sys
namespace = {"__name__": "__main__"}
for block in json.load(open(sys.argv[1])):
    code = "\\n" * (block["line"] - 1) + block["code"]
    exec(compile(code, block["page"], "exec"), namespace)
"""


def fenced_blocks(text: str) -> list[tuple[str, int, str]]:
    """``(language, first code line, code)`` of every fenced block, indented ones included."""
    lines = text.splitlines()
    blocks, i = [], 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, fence = m["indent"], m["fence"]
        info = m["info"].strip().lstrip("{").lstrip(".")
        lang = info.split()[0].rstrip("}").lower() if info else ""
        body, j = [], i + 1
        while j < len(lines):
            close = FENCE.match(lines[j])
            if (close and close["indent"] == indent and close["fence"][0] == fence[0]
                    and len(close["fence"]) >= len(fence) and not close["info"].strip()):
                break
            body.append(lines[j][len(indent):] if lines[j].startswith(indent) else lines[j].lstrip())
            j += 1
        blocks.append((lang, i + 2, "\n".join(body) + "\n"))
        i = j + 1
    return blocks


def examples_run_by_test_examples() -> set[str]:
    """The example scripts tests/test_examples.py runs (read from its ``run("script.py", ...)`` calls)."""
    return set(re.findall(r"""\brun\(\s*["']([\w.-]+\.py)["']""", (ROOT / "tests" / "test_examples.py").read_text()))


def page_work(page: Path) -> tuple[list[dict], list[tuple[str, list[str]]]]:
    """The page's python blocks to execute, and the example scripts to run with small arguments."""
    rel = str(page.relative_to(ROOT))  # in messages
    blocks, scripts = [], []
    tested_elsewhere = examples_run_by_test_examples()
    for lang, line, code in fenced_blocks(page.read_text()):
        if lang not in PYTHON:
            continue
        content = [ln for ln in code.splitlines() if ln.strip()]
        if "--8<--" not in code:
            blocks.append({"page": str(page), "line": line, "code": code})  # absolute: tracebacks show the line
            continue
        includes = [SNIPPET.match(ln) for ln in content]
        if not all(includes):
            raise AssertionError(f"{rel}:{line}: a python block must be either code or only plain "
                                 '--8<-- "path" includes (extend tests/test_docs.py for more)')
        for inc in includes:
            path = inc["path"]
            target = ROOT / path
            assert target.is_file(), f"{rel}:{line}: included file {path} does not exist"
            if path.startswith("examples/"):
                name = path.removeprefix("examples/")
                if name in tested_elsewhere:
                    continue
                assert name in EXAMPLE_ARGS, (f"{rel}:{line}: {path} is run neither by tests/test_examples.py "
                                              "nor here: add small arguments to EXAMPLE_ARGS")
                scripts.append((path, EXAMPLE_ARGS[name]))
            else:
                blocks.append({"page": str(target), "line": 1, "code": target.read_text()})
    return blocks, scripts


def _env() -> dict[str, str]:
    env = dict(os.environ, MUJOCO_GL="egl")
    # The pages document this checkout: import it, not whichever copy is installed.
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    return env


def _check(result: subprocess.CompletedProcess, what: str) -> None:
    if result.returncode != 0:
        pytest.fail(f"{what} failed (exit {result.returncode}):\n{result.stderr[-3000:]}", pytrace=False)


PYTHON_PAGES = [p for p in PAGES if any(lang in PYTHON for lang, _, _ in fenced_blocks(p.read_text()))]


@pytest.fixture(scope="module")
def fit_cache(tmp_path_factory) -> str:
    """One fit cache for every page: four pages fit the same default detector (Hopper, mass
    0.2-2.0, seed 0), a minute each; the first page to get there fits it, the others load it."""
    return str(tmp_path_factory.mktemp("fit-cache"))


@pytest.mark.parametrize("page", PYTHON_PAGES, ids=[str(p.relative_to(DOCS)) for p in PYTHON_PAGES])
def test_python_blocks_run(page, tmp_path, fit_cache):
    if str(page.relative_to(DOCS)) in MANIPULATION_PAGES and not HAVE_MANIPULATION:
        pytest.skip("the manipulation extra is not installed")
    blocks, scripts = page_work(page)
    if blocks:
        spec = tmp_path / "blocks.json"
        spec.write_text(json.dumps(blocks))
        result = subprocess.run([sys.executable, "-c", RUNNER, str(spec)], cwd=tmp_path,
                                env=dict(_env(), GALILAI_FIT_CACHE=fit_cache),
                                capture_output=True, text=True, timeout=600)
        _check(result, f"the python blocks of {page.relative_to(ROOT)}")
    for path, args in scripts:
        result = subprocess.run([sys.executable, str(ROOT / path), *args], cwd=tmp_path, env=_env(),
                                capture_output=True, text=True, timeout=600)
        _check(result, f"{path} (included in {page.relative_to(ROOT)})")


def test_block_parser():
    text = ('x\n```python\na = 1\n```\n```bash\nmake\n```\n??? example\n\n    ```python\n    --8<-- "examples/demo.py"\n'
            "    ```\n")
    assert fenced_blocks(text) == [("python", 3, "a = 1\n"), ("bash", 6, "make\n"),
                                   ("python", 11, '--8<-- "examples/demo.py"\n')]


def test_snippet_includes_of_examples():
    # deployment.md includes these two and relies on tests/test_examples.py to run them
    assert {"train_transfer_policy.py", "guarded_deployment.py"} <= examples_run_by_test_examples()
    blocks, scripts = page_work(DOCS / "deployment.md")
    assert scripts == [] and not any("def main" in b["code"] for b in blocks)


def _hook():
    pytest.importorskip("mkdocs")
    spec = importlib.util.spec_from_file_location("galilai_tables", DOCS / "hooks" / "galilai_tables.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("env_id", galilai_envs.ENV_IDS)
def test_every_env_has_a_page_with_its_generated_factor_table(env_id):
    marker = f"<!-- factor-table: {env_id} -->"
    pages = [p for p in (DOCS / "environments").glob("*.md") if marker in p.read_text()]
    assert pages, f"no page under docs/environments has the marker {marker}"
    if env_id in MANIPULATION_IDS and not HAVE_MANIPULATION:
        pytest.skip("the manipulation extra is not installed")
    table = _hook().render("factor-table", f": {env_id}", "test")
    rows = {line.split("|")[1].strip(" `"): line for line in table.splitlines()[2:]}
    for name, spec in env_factor_specs(env_id).items():
        assert name in rows, f"{env_id}: factor {name} missing from the generated table"
        assert spec.field and spec.field in rows[name] and spec.description in rows[name]


def test_hook_rejects_unknown_ids_and_markers():
    hook = _hook()
    from mkdocs.exceptions import PluginError

    for kind, rest in [("factor-table", ": GalilAI/Nope-v0"), ("factor-table", ""), ("fator-table", ": x"),
                       ("intervention-table", ": GalilAI/Hopper-v0 | only one")]:
        with pytest.raises(PluginError):
            hook.render(kind, rest, "test")


@needs_manipulation  # every env's factor table is on the site
def test_strict_build(tmp_path):
    pytest.importorskip("mkdocs")
    pytest.importorskip("material")
    pytest.importorskip("mkdocstrings_handlers.python")
    # From the repository root: snippet includes and the griffe extension are named relative to it.
    result = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(tmp_path / "site")],
                            cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=600)
    _check(result, "mkdocs build --strict")
    assert (tmp_path / "site" / "environments" / "hopper" / "index.html").is_file()

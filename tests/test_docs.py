"""The documentation site builds with warnings as errors, its links point at files, its examples run.

The test build renders the tutorials unexecuted (``AIFLOW_DOCS_EXECUTE=off``; ``make docs`` executes them, and
``tests/notebooks`` runs them): what it checks is that every page and docstring renders and every cross-reference
resolves (``-W``, ``nitpicky``), with no network access (no intersphinx, no linkcheck).
"""

import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = sorted(p for p in DOCS.rglob("*.md") if "_build" not in p.parts)
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)")


def sphinx(source: Path, out: Path, *extra: str, env: dict | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "AIFLOW_DOCS_EXECUTE": "off", **(env or {})}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    command = [
        sys.executable,
        "-m",
        "sphinx",
        "-W",
        "--keep-going",
        "-E",
        "-q",
        "-b",
        "html",
        "-d",
        str(out / "doctrees"),
        *extra,
        str(source),
        str(out / "html"),
    ]
    return subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)


@pytest.mark.slow
def test_the_site_builds_without_a_warning(tmp_path):
    result = sphinx(DOCS, tmp_path)
    assert result.returncode == 0, result.stderr[-6000:]
    html = tmp_path / "html"
    for page in (
        "index",
        "getting-started",
        "api/index",
        "guarantees",
        "references",
        "migration/from-pymdp",
        "migration/from-pytorch-mppi",
        "tutorials/03_mppi_physics",
        "experiments/push-pull",
    ):
        assert (html / f"{page}.html").is_file(), page
    api = sorted((html / "api" / "generated").glob("*.html"))
    assert len(api) > 60  # a page per module of aiflow, physics and tasks


@pytest.mark.slow
def test_a_broken_docstring_reference_fails_the_build(tmp_path):
    """The same configuration (``-c docs``) on a tiny project whose docstring names a function that does not exist
    and uses a bare ``|x|`` (a docutils substitution): both are errors, so CI fails on either."""
    package = tmp_path / "src"
    package.mkdir()
    (package / "broken_module.py").write_text(
        textwrap.dedent('''
        def documented(x):
            """Like :func:`no_such_function`, returns |x|."""
            return abs(x)
    ''')
    )
    source = tmp_path / "doc"
    source.mkdir()
    (source / "index.rst").write_text("Broken\n======\n\n.. automodule:: broken_module\n   :members:\n")
    result = sphinx(source, tmp_path / "out", "-c", str(DOCS), env={"PYTHONPATH": str(package)})
    assert result.returncode != 0
    assert "no_such_function" in result.stderr
    assert "Undefined substitution referenced" in result.stderr


@pytest.mark.parametrize("path", [ROOT / "README.md", *PAGES], ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_points_at_a_file_of_the_repository(path):
    text = path.read_text()
    for target in LINK.findall(text):
        if re.match(r"^[a-z]+:", target) or target.startswith("#"):
            continue
        file = (path.parent / target.split("#")[0]).resolve()
        assert file.exists(), f"{path.relative_to(ROOT)}: {target} does not exist"
        assert file.is_relative_to(ROOT), f"{path.relative_to(ROOT)}: {target} is outside the repository"


@pytest.mark.parametrize("path", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_pages_name_no_file_outside_the_repository(path):
    assert not re.search(r"(^|[\s`(])(/work/|/home/|\.\./\.\./\.\.)", path.read_text())


README_BLOCKS = set(re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S))
DOC_BLOCKS = [
    (page, block)
    for page in PAGES
    for block in re.findall(r"```python\n(.*?)```", page.read_text(), re.S)
    if block not in README_BLOCKS
]  # the README's own blocks run in tests/test_readme.py


@pytest.mark.slow
@pytest.mark.parametrize(
    "page, block", DOC_BLOCKS, ids=[f"{p.relative_to(DOCS)}-{i}" for i, (p, _) in enumerate(DOC_BLOCKS)]
)
def test_documentation_example_runs(page, block, tmp_path):
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
        "MPLBACKEND": "Agg",
    }
    result = subprocess.run(
        [sys.executable, "-c", block], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600
    )
    assert result.returncode == 0, f"{page.relative_to(ROOT)}:\n{block}\n{result.stderr[-3000:]}"

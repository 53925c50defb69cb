"""The documentation a user reads: every public name documented, the API reference builds
from the docstrings (pdoc), the examples run, the README's links resolve."""

from __future__ import annotations

import inspect
import os
import re
import runpy
import subprocess
import sys
from pathlib import Path

import pytest

import bsmc_jax

ROOT = Path(__file__).resolve().parent.parent


def test_every_public_function_and_class_has_a_docstring():
    missing = []
    for name in bsmc_jax.__all__:
        obj = getattr(bsmc_jax, name)
        if inspect.isfunction(obj) or inspect.isclass(obj):
            doc = (obj.__doc__ or "").strip()
            if not doc or doc.startswith(f"{obj.__name__}("):  # a dataclass's generated one
                missing.append(name)
    assert not missing, f"public names without a docstring: {missing}"


@pytest.mark.slow
def test_the_api_reference_builds_from_the_docstrings(tmp_path):
    pytest.importorskip("pdoc", reason="the API reference needs pdoc (the test extra)")
    res = subprocess.run(
        [sys.executable, "-m", "pdoc", "bsmc_jax", "tuning", "-o", str(tmp_path)],
        capture_output=True, text=True, cwd=ROOT, timeout=600,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    page = (tmp_path / "bsmc_jax.html").read_text()
    for name in ("BSMC", "ScheduledGains", "simulate_batch", "GainsFile"):
        assert name in page, name
    assert (tmp_path / "tuning" / "tuner.html").is_file()


EXAMPLES = sorted((ROOT / "examples").glob("*.py"))


@pytest.mark.slow
@pytest.mark.parametrize("script", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_the_examples_run(script, tmp_path, monkeypatch, capsys):
    # Run as ``python examples/NAME.py`` runs them, in this process (which already runs
    # float64, as each example asks): a fresh interpreter per example only added start-up.
    args = [str(tmp_path / "gains.json")] if script.stem == "tune_gains" else []
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", [str(script), *args])
    runpy.run_path(str(script), run_name="__main__")
    assert capsys.readouterr().out.strip()


def test_readme_and_docs_links_resolve_and_cite_only_the_projects_documents():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    for page in pages:
        text = page.read_text()
        assert "SPEC" not in text, f"{page.name} cites the team's notes"
        for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text):
            if target.startswith(("http://", "https://")):
                continue
            assert (page.parent / target).exists(), f"{page.name}: broken link {target}"

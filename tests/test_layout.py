"""Checks anyone can rerun on the layout: the library imports nothing from the tuner, and
outside ``bsmc_jax/systems/`` no code names a state index or a parameter of one system."""

import io
import pathlib
import re
import subprocess
import sys
import tokenize

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_importing_the_library_imports_nothing_from_tuning():
    code = "import sys, bsmc_jax; print(sorted(m for m in sys.modules if m.startswith('tuning')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def _sources(*folders):
    for folder in folders:
        for path in sorted((ROOT / folder).rglob("*.py")):
            if "systems" not in path.relative_to(ROOT).parts:
                yield path, path.read_text(encoding="utf-8")


def test_the_library_never_imports_the_tuner():
    bad = [str(p) for p, text in _sources("bsmc_jax")
           if re.search(r"^\s*(from|import)\s+tuning\b", text, re.M)]  # fmt: skip
    assert bad == []


#: A physical state indexed by a literal (``x[2]``, ``x0[0]``, ``traj.x[:, 2]``), or a
#: parameter or bound of one system by name.
STATE_INDEX = re.compile(r"\b(x|x0|x_next|\.x)\[\s*(:,\s*)?[0-9]\s*\]")
ONE_SYSTEM = re.compile(r"\b(M_scale|m_scale|l_scale|theta_max|p_max|CartPoleParams|"
                        r"cart_pole_dynamics|pendulum_recovery_time)\b")  # fmt: skip


def test_no_state_index_or_parameter_of_one_system_outside_its_module():
    """The same check by hand: ``grep -rnE '\\b(x|x0|x_next)\\[\\s*(:,\\s*)?[0-9]\\s*\\]'
    bsmc_jax tuning --include=*.py | grep -v bsmc_jax/systems/``."""
    hits = []
    for path, text in _sources("bsmc_jax", "tuning"):
        if path.name == "__init__.py" and path.parent.name == "bsmc_jax":
            continue  # the public re-exports
        for n, code in _code_lines(text):
            if STATE_INDEX.search(code) or ONE_SYSTEM.search(code):
                hits.append(f"{path.relative_to(ROOT)}:{n}: {code.strip()}")
    assert hits == [], "\n".join(hits)


def _code_lines(text):
    """``(line number, code)`` with strings and comments blanked out (docs may name examples)."""
    lines = text.splitlines()
    masked = [list(line) for line in lines]
    skip = {tokenize.STRING, tokenize.COMMENT}
    if sys.version_info >= (3, 12):
        skip |= {tokenize.FSTRING_START, tokenize.FSTRING_MIDDLE, tokenize.FSTRING_END}
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type not in skip:
            continue
        (r0, c0), (r1, c1) = tok.start, tok.end
        for r in range(r0, r1 + 1):
            row = masked[r - 1]
            a = c0 if r == r0 else 0
            b = c1 if r == r1 else len(row)
            row[a:b] = " " * (b - a)
    return [(n, "".join(row)) for n, row in enumerate(masked, 1)]


def test_the_check_has_teeth():
    code = 'theta = x[2]  # a state index\nname = "x[2] in a string is fine"\nm = traj.x[:, 0]\n'
    flagged = [n for n, c in _code_lines(code) if STATE_INDEX.search(c)]
    assert flagged == [1, 3]

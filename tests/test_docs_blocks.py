"""The runnable code blocks of README.md and docs/*.md run, and print what the docs say they print.

A block is runnable when the line before its fence is an HTML comment starting ``<!-- runnable``
(the fence's language must be python). Where the next fenced block after it is marked ``<!-- output -->``,
the block's standard output must match that block: the same words, and every number within 1 % of the
printed one or 2 units of its last printed digit (another BLAS or torch build may round differently).
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^(```+)\s*([\w+-]*)")
NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")


def blocks(path: Path) -> list[dict]:
    """The fenced blocks of ``path``: line, language, text and the marker comment before it (if any)."""
    lines = path.read_text().splitlines()
    out, i = [], 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        start, fence = i, m.group(1)
        j = i + 1
        while j < len(lines) and not lines[j].startswith(fence):
            j += 1
        before = lines[start - 1].strip() if start > 0 else ""
        out.append({"line": start + 1, "lang": m.group(2), "text": "\n".join(lines[start + 1 : j]) + "\n",
                    "marker": before if before.startswith("<!--") else ""})
        i = j + 1
    return out


def runnable() -> list[tuple[str, str, str | None]]:
    """(id, code, expected output or None) of every runnable block."""
    found = []
    for path in DOCS:
        bs = blocks(path)
        for k, b in enumerate(bs):
            if not b["marker"].startswith("<!-- runnable"):
                continue
            assert b["lang"] == "python", f"{path.name}:{b['line']}: a runnable block must be python, not {b['lang']!r}"
            after = bs[k + 1] if k + 1 < len(bs) else None
            expected = after["text"] if after is not None and after["marker"].startswith("<!-- output") else None
            found.append((f"{path.relative_to(ROOT)}:{b['line']}", b["text"], expected))
    return found


BLOCKS = runnable()


def test_the_readme_loop_is_runnable_and_shows_its_output():
    """The README's "Use the layer" loop is among the runnable blocks, with its output."""
    readme = [b for b in BLOCKS if b[0].startswith("README.md")]
    assert any("DynamicsLayer" in code and expected for _, code, expected in readme), [b[0] for b in BLOCKS]


def test_every_output_block_belongs_to_a_runnable_block():
    for path in DOCS:
        bs = blocks(path)
        for k, b in enumerate(bs):
            if b["marker"].startswith("<!-- output"):
                assert k > 0 and bs[k - 1]["marker"].startswith("<!-- runnable"), f"{path.name}:{b['line']}"


def same_output(got: str, want: str) -> str | None:
    """None where ``got`` matches ``want`` (the words exactly, the numbers within tolerance), else the first difference."""
    got_lines, want_lines = got.strip().splitlines(), want.strip().splitlines()
    if len(got_lines) != len(want_lines):
        return f"{len(got_lines)} lines printed, the docs show {len(want_lines)}"
    for g, w in zip(got_lines, want_lines):
        if NUMBER.sub("#", g).split() != NUMBER.sub("#", w).split():
            return f"printed {g!r}, the docs show {w!r}"
        for a, b in zip(NUMBER.findall(g), NUMBER.findall(w)):
            digits = len(b.split(".")[1]) if "." in b and "e" not in b.lower() else 0
            if not math.isclose(float(a), float(b), rel_tol=1e-2, abs_tol=2 * 10.0 ** -digits):
                return f"printed {g!r}, the docs show {w!r} ({a} against {b})"
    return None


def test_same_output_notices_a_difference():
    """The comparison is not vacuous: another number, word or line count is a difference."""
    assert same_output("step 0  loss 70.621\n", "step 0  loss 70.621") is None
    assert same_output("step 0  loss 70.622\n", "step 0  loss 70.621") is None  # within 2 units of the last digit
    assert same_output("step 0  loss 75.000\n", "step 0  loss 70.621") is not None
    assert same_output("step 0  cost 70.621\n", "step 0  loss 70.621") is not None
    assert same_output("step 0\nstep 1\n", "step 0") is not None


@pytest.mark.parametrize("where,code,expected", BLOCKS, ids=[b[0] for b in BLOCKS])
def test_block_runs(where, code, expected, tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")])}
    run = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, f"{where} failed:\n{run.stderr[-3000:]}"
    if expected is not None:
        problem = same_output(run.stdout, expected)
        assert problem is None, f"{where}: {problem}"

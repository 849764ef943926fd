"""The README's "Use the layer" loop runs as written, and its loss and tool error fall."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_snippet() -> str:
    """The first Python code block of the README."""
    text = README.read_text()
    match = re.search(r"```python\n(.*?)```", text, flags=re.S)
    assert match, "the README has no Python code block"
    return match.group(1)


def test_readme_loop_runs_as_written_and_learns():
    torch.manual_seed(0)  # the loop samples its targets with torch.rand
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(readme_snippet(), str(README), "exec"), {"__name__": "__readme__"})
    rows = re.findall(r"step\s+(\d+)\s+loss\s+([\d.]+)\s+tool error\s+([\d.]+) mm", out.getvalue())
    assert len(rows) >= 3, out.getvalue()
    losses = [float(r[1]) for r in rows]
    errors = [float(r[2]) for r in rows]
    assert losses[-1] < 0.5 * losses[0], out.getvalue()
    assert errors[-1] < 0.6 * errors[0], out.getvalue()

"""Names in a replay page are data, never markup (issue 27, low item: a run directory named ``x<!--<script>``).

Inside a ``<script>`` element, ``<!--`` followed by ``<script`` puts the HTML parser into its "double escaped" state,
where the element's own ``</script>`` no longer ends it: the rest of the page became script. Every JSON the page
embeds in a script now carries ``<``, ``>`` and ``&`` as ``\\u`` escapes; the title element is HTML-escaped.
"""

from __future__ import annotations

import html
import json
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import bandprec
from bandprec import viewer

pytest.importorskip("meshcat", reason="the HTML replay needs the optional meshcat package: pip install 'bandprec[viz]'")

Q0 = np.array([0.0, -1.2, 1.6, -1.97, -1.57, 0.0])
NASTY = ["x<!--<script>", "</script><script>alert(1)</script>", "a & b <!-- --> c", "<SCRIPT>", "ü\u2028\"'\\"]


def _ours(text: str) -> str:
    """The page without meshcat's inlined viewer script (not ours to check)."""
    start = text.index("<script>\n", text.index('type="application/json"'))
    end = text.index("</script>", start) + len("</script>")
    return text[:start] + text[end:]


def _check(text: str, title: str) -> None:
    ours = _ours(text)
    assert "<!--" not in ours
    assert len(re.findall(r"<script", ours, re.I)) == len(re.findall(r"</script>", ours, re.I))
    assert f"<title>{html.escape(title)}</title>" in text
    options = re.search(r"var options = (.*);\n", text).group(1)
    assert not re.search(r"[<>&]", options)
    assert json.loads(options)["title"] == title


@settings(max_examples=5, deadline=None)
@given(title=st.one_of(st.sampled_from(NASTY), st.text(alphabet="<!-/>&scriptSCRIPT x", min_size=1, max_size=30)))
def test_a_title_is_inert_in_the_page(tmp_path_factory, title):
    path = tmp_path_factory.mktemp("escape") / "replay.html"
    q = Q0 + np.linspace(0.0, 0.2, 4)[1:, None]
    viewer.replay_html(bandprec.model.robots.ur10(), q, 0.008, path, start=Q0, title=title, compress=False)
    text = path.read_text(encoding="utf-8")
    _check(text, title)
    assert len(viewer.read_commands(path)) > 0  # the scene is still read back


def test_a_run_directory_named_like_markup_replays(tmp_path):
    from bandprec.training.train import resolve_config, train

    run = tmp_path / "x<!--<script>"
    config = resolve_config({"task": "reaching", "steps": 1, "workers": 0,
                             "task_options": {"knots": 8, "hidden": 8, "test_grid": 2, "reach_time": None}})
    train(config, run, progress=False, tensorboard=False)
    rep = viewer.replay_run(run, tmp_path / "show.html", count=1, gap=0.0, compress=False)
    _check(rep.path.read_text(encoding="utf-8"), "reaching: 1 test-set trajectories of x<!--<script>")

r"""Stills of the HTML replay for the docs: docs/img/replay_catch.png (caught) and docs/img/replay_lost.png (lost).

    .venv/bin/python benchmarks/render_stills.py [--model MODEL] [--out docs/img] [--html-dir DIR]

Plans the README's example throw with the shipped model (or ``--model``), simulates it in
MuJoCo at the default contact (restitution 0.3: caught) and with a lively ball (restitution
0.7: it bounces out of the bat), writes the two replays (``bandprec_catching.pictures.replay``) and
screenshots each with headless Chromium (``bandprec.viewer.screenshot``; Debian:
``apt-get install chromium``): the caught ball just after the catch, the lost one a quarter
of a second after it left the bat. The HTML files (about 5 MB each) go to ``--html-dir``
(default: a temporary folder), not into the repository.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
from bandprec_catching.physics.simulation import ContactConfig, simulate
from bandprec_catching.pictures import replay
from bandprec_catching.plan.planner import Catcher
from PIL import Image

from bandprec import viewer

THROW = ([4.29, 0.22, -0.87], [-3.29, -0.13, 5.75])  # README's example (docs/img/catch_example)
MAX_BYTES = 500_000


def _still(html: Path, png: Path, t: float, size: tuple[int, int]) -> None:
    viewer.screenshot(html, png, t=t, size=size)
    image = Image.open(png).convert("RGB")
    if png.stat().st_size > MAX_BYTES:  # an adaptive palette keeps the shading and shrinks the file
        image.quantize(256).save(png, optimize=True)
    colours = len(np.unique(np.asarray(image).reshape(-1, 3), axis=0))
    print(f"written {png} ({png.stat().st_size / 1e3:.0f} kB, {colours} colours, t = {t:.3f} s)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", help="model file or run directory (default: the shipped model)")
    parser.add_argument("--out", default="docs/img", help="folder of the PNG stills (default docs/img)")
    parser.add_argument("--html-dir", help="keep the HTML replays here (default: a temporary folder)")
    parser.add_argument("--size", type=int, nargs=2, default=(1100, 700), metavar=("W", "H"))
    args = parser.parse_args()
    if viewer.find_chromium() is None:
        raise SystemExit("no Chromium on PATH: apt-get install chromium")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    plan = Catcher.load(args.model).plan(np.array([THROW[0]]), np.array([THROW[1]]))
    if not plan.ok[0]:
        raise SystemExit("the model cannot serve the example throw")
    with tempfile.TemporaryDirectory(prefix="bandprec-replays-") as tmp:
        html_dir = Path(args.html_dir or tmp)
        html_dir.mkdir(parents=True, exist_ok=True)
        for name, contact in (("catch", ContactConfig()), ("lost", ContactConfig(restitution=0.7))):
            result = simulate(plan, contact, record=True)
            rec = result.recordings[0]
            verdict = str(result.verdict[0])
            print(f"{name}: restitution {contact.restitution}: {verdict}")
            if name == "catch":
                t = float(plan.t_catch[0]) + 0.04
            else:  # a quarter of a second after the ball is 10 cm from the bat's centre
                away = np.linalg.norm(rec.ball - rec.bat_position, axis=1) > 0.1
                away &= rec.time > plan.t_catch[0]
                t = float(rec.time[np.argmax(away)]) + 0.25 if away.any() else float(rec.time[-1])
            html = html_dir / f"replay_{name}.html"
            rep = replay.replay_html(plan, html, 0, result, contact=contact)
            print(f"  {html}: {rep.size / 1e6:.1f} MB, {rep.knots} robot poses, {rep.meshes} meshes, {rep.duration:.2f} s")
            _still(html, out / f"replay_{name}.png", min(t, rep.duration), tuple(args.size))


if __name__ == "__main__":
    main()

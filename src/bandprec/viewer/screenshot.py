"""Stills of a replay: a PNG at a given time, taken by headless Chromium with software WebGL."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from bandprec.viewer.page import check_output_path

__all__ = ["find_chromium", "screenshot"]


def find_chromium() -> str | None:
    """The path of a Chromium or Chrome executable on ``PATH``, or ``None``."""
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        found = shutil.which(name)
        if found:
            return found
    return None


def screenshot(
    html_path: str | os.PathLike[str], png_path: str | os.PathLike[str], *, t: float | None = None,
    size: tuple[int, int] = (1000, 650), gui: bool = False, grid: bool = False, browser: str | None = None,
    budget_ms: int = 10000, timeout: float = 180.0,
) -> Path:
    """A PNG of a replay at time ``t`` (paused there; ``None``: as it opens), taken by headless Chromium with
    software WebGL (SwiftShader). ``gui``: show meshcat's controls; ``grid``: its floor grid (SwiftShader drops
    the grid lines that pass behind the camera, so by default the stills show the floor plane only).
    Returns ``png_path``."""
    import subprocess

    html_file = Path(html_path).resolve()
    if not html_file.is_file():
        raise ValueError(f"no replay file {html_file}")
    out = check_output_path(png_path).resolve()
    exe = browser or find_chromium()
    if exe is None:
        raise RuntimeError("no Chromium found on PATH (Debian: apt-get install chromium)")
    fragment = "&".join(([f"t={t:.6g}"] if t is not None else []) + ([] if gui else ["gui=0"]) + ([] if grid else ["grid=0"]))
    url = html_file.as_uri() + (f"#{fragment}" if fragment else "")
    with tempfile.TemporaryDirectory(prefix="bandprec-chromium-") as profile:
        cmd = [
            exe, "--headless=new", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--hide-scrollbars",
            "--mute-audio", "--no-first-run", f"--user-data-dir={profile}", f"--window-size={size[0]},{size[1]}",
            f"--virtual-time-budget={int(budget_ms)}", f"--screenshot={out}", url,
        ]
        if hasattr(os, "geteuid") and os.geteuid() == 0:
            cmd.insert(1, "--no-sandbox")  # Chromium refuses to run as root inside its sandbox
        out.unlink(missing_ok=True)
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if not out.is_file() or out.stat().st_size == 0:
        tail = "\n".join(proc.stderr.strip().splitlines()[-5:])
        raise RuntimeError(f"Chromium wrote no screenshot (exit {proc.returncode}): {tail}")
    return out

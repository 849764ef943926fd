"""A Ctrl-C while the command is still starting (importing torch, Pinocchio, the plugins) is a clean exit.

``import bandprec.cli`` loads none of them (bandprec's public names load on first use), so the interrupt
lands inside the command's own handler: one line, exit code 130, no traceback.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest


def test_importing_the_command_line_loads_neither_torch_nor_pinocchio():
    code = "import sys, bandprec.cli; print(sorted(m for m in ('torch', 'pinocchio') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("after", [0.3, 0.8])
def test_ctrl_c_while_starting_is_one_line_and_130(tmp_path, after):
    proc = subprocess.Popen(
        [sys.executable, "-m", "bandprec", "train", "reaching", "--steps", "1", "--out", str(tmp_path / "run")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    time.sleep(after)
    if proc.poll() is not None:
        pytest.skip(f"the command had ended within {after} s: nothing to interrupt")
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    if proc.returncode == 0 and "train reaching" in err:  # seen in full runs only; alone, the signal lands in time
        pytest.skip("the command had finished its one-step training when the signal came: nothing was interrupted")
    assert proc.returncode == 130, err
    assert "Traceback" not in err, err
    assert err.strip().splitlines()[-1] == "bandprec: interrupted", err

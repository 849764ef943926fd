"""Training curves from a run's ``log.csv``: loss terms, loss weights and learning rate against steps."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np

from bandprec.training.rundir import RunDir

__all__ = ["load_log", "plot_run", "pyplot", "save_figure"]


def load_log(run_dir: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """The columns of ``RUN_DIR/log.csv`` as float arrays."""
    path = RunDir(run_dir).log
    if not path.is_file():
        raise FileNotFoundError(f"no training log at {path} (is {run_dir} a bandprec run directory?)")
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    if rows and any(v in (None, "") for v in rows[-1].values()):
        rows = rows[:-1]  # a run still writing its last row
    if not rows:
        raise ValueError(f"{path} holds no logged steps yet")
    try:
        return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path} is not a bandprec training log: {exc}") from None


def pyplot():
    """matplotlib.pyplot with the file-only Agg backend, or a clear error if matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ImportError("plotting needs matplotlib: pip install 'bandprec[plot]'") from None
    return plt


def save_figure(fig, path: str | os.PathLike[str], dpi: int = 100) -> Path:
    """Lay out, write (creating the folder) and close a matplotlib figure."""
    plt = pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def _smooth(x: np.ndarray, window: int) -> np.ndarray:
    """Running mean over ``window`` steps (the logged values are single mini-batches)."""
    if window <= 1:
        return x
    c = np.cumsum(np.insert(x, 0, 0.0))
    out = (c[window:] - c[:-window]) / window
    return np.concatenate([np.cumsum(x[: window - 1]) / np.arange(1, window), out])


def plot_run(run_dir: str | os.PathLike[str], out: str | os.PathLike[str] | None = None) -> Path:
    """Draw the loss terms (weighted and unweighted), the weights and the learning rate; returns the PNG path.

    Loss curves are running means over 1 % of the steps; terms that stay 0 are left out.
    """
    plt = pyplot()
    log = load_log(run_dir)
    steps = log["step"]
    window = max(1, len(steps) // 100)
    weights = {k[2:]: v for k, v in log.items() if k.startswith("w_")}
    skip = ("step", "lr", "total", "time")
    terms = [k for k in log if k not in skip and not k.startswith(("w_", "x_", "step_")) and log[k].any()]
    fig, axes = plt.subplots(4, 1, figsize=(9, 12), sharex=True)
    axes[0].plot(steps, _smooth(log["total"], window), color="k", lw=1.5, label="total")
    for k in terms:
        if k in weights and (weights[k] * log[k]).any():
            axes[0].plot(steps, _smooth(weights[k] * log[k], window), lw=1.0, label=f"α·{k}")
    title = f"training run {Path(run_dir).name} (running mean over {window} steps)"
    axes[0].set(yscale="log", ylabel="weighted loss", title=title)
    for k in terms:
        axes[1].plot(steps, _smooth(log[k], window), lw=1.0, label=k)
    axes[1].set(yscale="log", ylabel="loss term (unweighted)")
    for k, v in weights.items():
        axes[2].plot(steps, v, lw=1.2, label=f"α {k}")
    axes[2].set(yscale="symlog", ylabel="weight α")
    axes[3].plot(steps, log["lr"], color="tab:blue")
    axes[3].set(yscale="log", ylabel="learning rate", xlabel="step")
    for ax in axes[:3]:
        ax.legend(fontsize=7, ncol=3, loc="upper right")
    for ax in axes:
        ax.grid(alpha=0.3)
    return save_figure(fig, Path(out) if out is not None else Path(run_dir) / "training.png")

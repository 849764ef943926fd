"""Planning catches with a trained model: ``Catcher.load(path).plan(p0, v0)`` (Sec. 5.5)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from bandprec import Trajectory
from bandprec.train import CheckpointError, load_checkpoint, save_atomic

from .refinement import METHODS, Method
from .refinement import refine as refine_plans
from .scene import SceneConfig
from .task import Catching

__all__ = ["SHIPPED_MODEL", "Catcher", "Plan", "export"]

#: The model shipped inside the package (trained with the default schedule).
SHIPPED_MODEL = "model/catcher.pt"
#: A throw is served only if the networks' inputs lie within this many standard
#: deviations of the training distribution's.
MAX_Z_SCORE = 4.0


@dataclass
class Plan:
    """Planned catches for N throws (world frame, SI units)."""

    q: np.ndarray  #: [N, T, D] joint trajectory, knots 1..T (knot t at t·Δt after t = 0)
    q_start: np.ndarray  #: [D] the learned start configuration, at rest
    t_catch: np.ndarray  #: [N] catch time, s after t = 0 (0 where not ok)
    p_catch: np.ndarray  #: [N, 3] ball position at t_catch
    v_catch: np.ndarray  #: [N, 3] ball velocity at t_catch
    ok: np.ndarray  #: [N] bool: false for throws the model cannot serve (their q rests at q_start)
    p0: np.ndarray  #: [N, 3] the throws as given: initial ball position at t = 0
    v0: np.ndarray  #: [N, 3] initial ball velocity at t = 0
    dt: float = 0.008
    scene: SceneConfig = SceneConfig()  #: the geometry the model was trained for (mount, bat, ball)
    #: [N] bool with our refinement: whether its solve converged (where not, q is the network's plan)
    refined: np.ndarray | None = None

    def trajectory(self) -> Trajectory:
        """The plan as a :class:`bandprec.Trajectory` (q, q_start per throw, t_catch and p_catch in ``extras``)."""
        return Trajectory(
            torch.from_numpy(self.q), torch.from_numpy(self.q_start).expand(len(self.q), -1),
            {"t_catch": torch.from_numpy(self.t_catch), "p_catch": torch.from_numpy(self.p_catch)},
        )


class Catcher:
    """A trained catching model with its task (scene, kinematics)."""

    def __init__(self, task: Catching, model: torch.nn.Module) -> None:
        self.task = task
        self.model = model.eval()

    @classmethod
    def load(cls, path: str | os.PathLike[str] | None = None) -> Catcher:
        """Load an exported model (see :func:`export`) or a run directory (its ``config.json`` and final
        model, else its last checkpoint); no path: the model shipped with the package."""
        if path is None:
            ref = resources.files("bandprec_catching").joinpath(SHIPPED_MODEL)
            if not ref.is_file():
                raise CheckpointError("this installation ships no trained catching model")
            path = Path(str(ref))
        path = Path(path)
        if path.is_dir():
            from bandprec.train import load_run

            _config, task, model = load_run(path)
            return cls(task, model)
        data = load_checkpoint(path)
        task = Catching(**data.get("task_options", {}))
        model = task.build_model()
        try:
            model.load_state_dict(data["model"])
        except (KeyError, RuntimeError) as exc:
            raise CheckpointError(f"{path} is not a catching model: {str(exc).splitlines()[0]}") from None
        return cls(task, model)

    @torch.no_grad()
    def plan(
        self, p0: np.ndarray, v0: np.ndarray, refine: bool | Method = True, iterations: int = 1
    ) -> Plan:
        """Plan catches for ``[N, 3]`` initial ball positions and velocities (at t = 0).

        ``refine``: the a-posteriori refinement (:mod:`bandprec_catching.refinement`): ``True``
        (ours, ``"kinematic"``), ``False`` (``"none"``), ``"network"`` (the paper's, ``iterations``
        passes) or ``"both"``.
        """
        method = ("kinematic" if refine else "none") if isinstance(refine, bool) else refine
        if method not in METHODS:
            raise ValueError(f"refine must be true, false or one of {METHODS}, got {refine!r}")
        p0 = np.atleast_2d(np.asarray(p0, dtype=np.float64))
        v0 = np.atleast_2d(np.asarray(v0, dtype=np.float64))
        if p0.ndim != 2 or p0.shape[1] != 3 or p0.shape != v0.shape or len(p0) == 0:
            raise ValueError(f"p0 and v0 must both be [N, 3] arrays with N ≥ 1, got {p0.shape} and {v0.shape}")
        if not (np.isfinite(p0).all() and np.isfinite(v0).all()):
            raise ValueError("p0 and v0 must be finite")
        throws = torch.from_numpy(np.concatenate([p0, v0], axis=1))
        traj = refine_plans(self.task, self.model, throws, method, iterations)
        ok = traj.extras["ok"] & (traj.extras["input_z"] <= MAX_Z_SCORE)
        rest = traj.q_start[:, None, :].expand_as(traj.q)
        q = torch.where(ok[:, None, None], traj.q, rest)
        zero = torch.zeros_like(traj.extras["t_catch"])
        return Plan(
            q=q.numpy().copy(),
            q_start=traj.q_start[0].numpy().copy(),
            t_catch=torch.where(ok, traj.extras["t_catch"], zero).numpy().copy(),
            p_catch=torch.where(ok[:, None], traj.extras["p_catch"], 0.0).numpy().copy(),
            v_catch=torch.where(ok[:, None], traj.extras["v_catch"], 0.0).numpy().copy(),
            ok=ok.numpy().copy(),
            p0=p0.copy(),
            v0=v0.copy(),
            dt=self.task.dt,
            scene=self.task.scene,
            refined=traj.extras["refined"].numpy() & ok.numpy() if "refined" in traj.extras else None,
        )


def export(run_dir: str | os.PathLike[str], path: str | os.PathLike[str]) -> None:
    """Write a run's final model as a planner file (``task_options`` + weights), atomically."""
    from bandprec.train import load_run

    config, _task, model = load_run(run_dir)
    save_atomic(
        {"format": 1, "task": "catching", "task_options": config.task_options, "model": model.state_dict()}, Path(path)
    )

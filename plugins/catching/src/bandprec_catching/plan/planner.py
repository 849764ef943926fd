"""Planning catches with a trained model: ``Catcher.load(path).plan(p0, v0)`` (Sec. 5.5)."""

from __future__ import annotations

import json
import numbers
import os
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from bandprec import Trajectory
from bandprec.errors import CheckpointError
from bandprec.training.rundir import FORMAT, RunDir, load_checkpoint, load_run, load_weights, save_atomic
from bandprec_catching.ball import GRAVITY
from bandprec_catching.plan.inference import FrozenModel
from bandprec_catching.plan.networks import CatchingModel
from bandprec_catching.plan.refinement import METHODS, Method, _threads_for, catch_distances, correct_catches
from bandprec_catching.plan.refinement import refine as refine_plans
from bandprec_catching.scene import SceneConfig
from bandprec_catching.task import Catching

__all__ = ["CATCH_TOLERANCE", "SHIPPED_MODEL", "Catcher", "Plan", "export"]

#: The model shipped inside the package (trained with the default schedule).
SHIPPED_MODEL = "model/catcher.pt"
#: A throw is served only if the networks' inputs lie within this many standard
#: deviations of the training distribution's.
MAX_Z_SCORE = 4.0
#: A plan is ok (expected to catch) only if it puts the ball's centre within this distance of
#: the bat's seat f(q) at the catch (m): about the shipped model's mean catch error on its test grid
#: without refinement (20.8 mm); in MuJoCo hardly a plan more than 15 mm off is caught (docs/catching.md).
CATCH_TOLERANCE = 0.020


@dataclass
class Plan:
    """Planned catches for N throws (world frame, SI units).

    ``served``: the model could plan the throw: its ball crosses z = 0 going down (eq. 25) and the
    networks' inputs lie within :data:`MAX_Z_SCORE` standard deviations of the training
    distribution's. Where it is false, q rests at q_start and t_catch, p_catch, v_catch are 0.
    ``ok``: the plan is expected to catch: served, and its own bat–ball distance at the catch
    ``catch_error`` = ‖f(q(t_catch)) − p_catch‖ (that of the refined plan, with a refinement) is at
    most ``tolerance``. A served plan that is not ok (with our refinement: a catch point the arm
    cannot reach) still holds its trajectory, to look at, not to execute. ``reason`` says why a
    throw is not ok ("" where it is).
    """

    q: np.ndarray  #: [N, T, D] joint trajectory, knots 1..T (knot t at t·Δt after t = 0)
    q_start: np.ndarray  #: [D] the learned start configuration, at rest
    t_catch: np.ndarray  #: [N] catch time, s after t = 0 (0 where not served)
    p_catch: np.ndarray  #: [N, 3] ball position at t_catch
    v_catch: np.ndarray  #: [N, 3] ball velocity at t_catch
    ok: np.ndarray  #: [N] bool: served and within the tolerance: the plan is expected to catch
    p0: np.ndarray  #: [N, 3] the throws as given: initial ball position at t = 0
    v0: np.ndarray  #: [N, 3] initial ball velocity at t = 0
    dt: float = 0.008
    scene: SceneConfig = SceneConfig()  #: the geometry the model was trained for (mount, bat, ball)
    #: [N] bool with our refinement: whether its solve converged (where not, q is the network's plan)
    refined: np.ndarray | None = None
    served: np.ndarray | None = None  #: [N] bool: q is the model's plan (None: as ``ok``)
    catch_error: np.ndarray | None = None  #: [N] m: ‖f(q(t_catch)) − p_catch‖ of the plan (NaN where not served)
    reason: np.ndarray | None = None  #: [N] str: why the throw is not ok ("" where it is)
    tolerance: float = CATCH_TOLERANCE  #: m: the largest catch_error of an ok plan

    def __post_init__(self) -> None:
        if self.served is None:
            self.served = np.asarray(self.ok, dtype=bool).copy()
        if self.reason is None:
            self.reason = np.where(self.ok, "", "not ok")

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
        """Load a model file (a run's ``model.pt`` or ``checkpoint.pt``, or one written by :func:`export` or
        :meth:`save`) or a run directory (its ``config.json`` and final model, else its last checkpoint); no
        path: the model shipped with the package.

        A model file carries the task options it was trained with (its scene: mount, bat, ball), and the
        planner uses them; a file of an older version without them loads for the default scene, with a
        warning that says so. The task options are checked (bounded) before the model is built, and the
        weights' shapes against that model before they are loaded; a model of another task is refused by name."""
        if path is None:
            ref = resources.files("bandprec_catching").joinpath(SHIPPED_MODEL)
            if not ref.is_file():
                raise CheckpointError("this installation ships no trained catching model")
            path = Path(str(ref))
        path = Path(path)
        if path.is_dir():

            name = _run_task(path)
            if name is not None and name != "catching":
                raise CheckpointError(f"{path} is a run of task {name!r}, not a catching model")
            config, task, model = load_run(path)
            if not isinstance(task, Catching):
                raise CheckpointError(f"{path} is a run of task {config.task!r}, not a catching model")
            return cls(task, model)
        data = load_checkpoint(path)
        name = _file_task(data)
        if name is not None and name != "catching":
            raise CheckpointError(f"{path} is a model of task {name!r}, not a catching model")
        options = data.get("task_options")
        if options is None:  # a file of an older version: its scene is not known
            default = SceneConfig()
            warnings.warn(
                f"{path} holds no task options (written by an older version): it is planned for the default catching "
                f"scene (the UR10's base at {default.base_position} m, a {1e3 * default.r_ball:g} mm ball; "
                "docs/catching.md); if it was trained for another, load its run directory instead",
                stacklevel=2,
            )
            options = {}
        if not isinstance(options, dict) or not all(isinstance(k, str) for k in options):
            raise CheckpointError(f"{path} holds no valid task options (not a mapping of names)")
        try:
            task = Catching(**options)
        except ValueError as exc:
            raise CheckpointError(f"{path} holds invalid task options: {exc}") from None
        model = task.build_model()
        load_weights(model, data.get("model"), path, "the catching model of its task options")
        return cls(task, model)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the model as a planner file with its task options (the scene it plans for), atomically."""
        options = json.loads(json.dumps(dict(self.task.options)))  # plain data, as a run's config.json holds them
        save_atomic({"format": FORMAT, "task": "catching", "task_options": options, "model": self.model.state_dict()},
                    Path(path))

    @torch.no_grad()
    def plan(
        self, p0: np.ndarray, v0: np.ndarray, refine: bool | Method = True, iterations: int = 1,
        tolerance: float = CATCH_TOLERANCE,
    ) -> Plan:
        """Plan catches for ``[N, 3]`` initial ball positions and velocities (at t = 0).

        ``refine``: the a-posteriori refinement (:mod:`bandprec_catching.plan.refinement`): ``True``
        (ours, ``"kinematic"``), ``False`` (``"none"``), ``"network"`` (the paper's, ``iterations``
        passes) or ``"both"``. ``tolerance`` (m): the largest bat–ball distance at the catch of a
        plan that is ``ok`` (:class:`Plan`). Only the served throws are planned.
        """
        method = ("kinematic" if refine else "none") if isinstance(refine, bool) else refine
        if method not in METHODS:
            raise ValueError(f"refine must be true, false or one of {METHODS}, got {refine!r}")
        if isinstance(tolerance, (bool, np.bool_)) or not isinstance(tolerance, numbers.Real) or not tolerance >= 0:
            raise ValueError(f"tolerance must be a non-negative number of metres, got {tolerance!r}")
        if isinstance(iterations, (bool, np.bool_)) or not isinstance(iterations, numbers.Integral) or iterations < 1:
            raise ValueError(f"iterations must be a positive whole number (passes of the refinement), got {iterations!r}")
        iterations = int(iterations)
        p0 = np.atleast_2d(np.asarray(p0, dtype=np.float64))
        v0 = np.atleast_2d(np.asarray(v0, dtype=np.float64))
        if p0.ndim != 2 or p0.shape[1] != 3 or p0.shape != v0.shape or len(p0) == 0:
            raise ValueError(f"p0 and v0 must both be [N, 3] arrays with N ≥ 1, got {p0.shape} and {v0.shape}")
        bad = np.flatnonzero(~(np.isfinite(p0).all(axis=1) & np.isfinite(v0).all(axis=1)))
        if len(bad):
            raise ValueError(f"p0 and v0 must be finite; throw(s) {bad[:10].tolist()} hold NaN or infinity")
        throws = np.concatenate([p0, v0], axis=1)
        # the common case: the networks in NumPy (bandprec_catching.plan.inference); another model class runs in torch
        frozen = FrozenModel.of(self.model) if method in ("kinematic", "none") and type(self.model) is CatchingModel else None
        if frozen is not None:
            timing = frozen.timing(throws)
        else:
            with _threads_for(len(throws)):
                timing = {k: v.numpy() for k, v in self.model.timing(torch.from_numpy(throws)).items()}
        # within 4σ all of the catch-time network's inputs, and so t_catch, are finite (NaN fails the test)
        served = timing["ok"] & (timing["input_z"] <= MAX_Z_SCORE)
        n, q_start = len(p0), self.model.q0.detach().numpy().copy()
        geometry = self.task.geometry
        q = np.broadcast_to(q_start, (n, geometry.knots, len(q_start))).copy()
        t_catch, p_catch, v_catch, error = np.zeros(n), np.zeros((n, 3)), np.zeros((n, 3)), np.full(n, np.nan)
        refined = np.zeros(n, dtype=bool) if method in ("kinematic", "both") else None
        if served.any():
            sub = {k: v[served] for k, v in timing.items()}
            t_catch[served], p_catch[served], v_catch[served] = sub["t_catch"], sub["p_catch"], sub["v_catch"]
            if frozen is not None:
                knots = frozen.trajectory(sub)
                start = np.broadcast_to(q_start, (len(knots), len(q_start)))
                if method == "kinematic":
                    q[served], refined[served], error[served] = correct_catches(
                        geometry, knots, start, sub["t_catch"], sub["p_catch"]
                    )
                else:
                    q[served] = knots
                    error[served] = catch_distances(geometry, knots, start, sub["t_catch"], sub["p_catch"])
            else:
                x = refine_plans(
                    geometry, self.model, torch.from_numpy(throws[served]), method, iterations,
                    {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in sub.items()},
                )
                q[served], error[served] = x.q.numpy(), x.extras["catch_error"].numpy()
                for name, out in (("t_catch", t_catch), ("p_catch", p_catch), ("v_catch", v_catch)):
                    out[served] = x.extras[name].numpy()  # the model's own (a subclass may adjust them)
                if refined is not None:
                    refined[served] = x.extras["refined"].numpy()
        with np.errstate(invalid="ignore"):
            ok = served & (error <= tolerance)
        return Plan(
            q=q, q_start=q_start, t_catch=t_catch, p_catch=p_catch, v_catch=v_catch, ok=ok, p0=p0.copy(), v0=v0.copy(),
            dt=geometry.dt, scene=geometry.scene, refined=refined, served=served, catch_error=error,
            reason=_reasons(ok, p0, v0, timing, error, refined, float(tolerance)), tolerance=float(tolerance),
        )


def _reasons(
    ok: np.ndarray, p0: np.ndarray, v0: np.ndarray, timing: Mapping[str, np.ndarray], error: np.ndarray,
    refined: np.ndarray | None, tolerance: float,
) -> np.ndarray:
    """Per throw, why it is not ok ("" where it is): the first of the planner's checks it fails."""
    reason = [""] * len(ok)
    z, crosses, t_catch = timing["input_z"], timing["ok"], timing["t_catch"]
    for i in np.flatnonzero(~ok):
        with np.errstate(over="ignore", invalid="ignore"):  # absurd but finite throws (coordinates near 1e308)
            overflow = not (np.isfinite(v0[i, 2] ** 2 - 2.0 * GRAVITY[2] * p0[i, 2]) and np.isfinite(z[i])
                            and np.isfinite(t_catch[i]))
        if overflow:
            reason[i] = "its numbers overflow float64 arithmetic (far outside the training distribution)"
        elif not crosses[i]:
            reason[i] = "the ball never crosses z = 0 going down (eq. 25)"
        elif not z[i] <= MAX_Z_SCORE:
            reason[i] = (f"far outside the training distribution: an input of the catch-time network lies {z[i]:.3g} "
                         f"standard deviations from the training mean (at most {MAX_Z_SCORE:g})")
        else:
            reason[i] = (f"the bat–ball distance at the catch is {1e3 * error[i]:.1f} mm, more than the tolerance "
                         f"of {1e3 * tolerance:g} mm")
            if refined is not None and not refined[i]:
                reason[i] += "; our refinement did not converge (the arm cannot reach the catch point with that bat axis)"
    return np.array(reason, dtype=str)


def _file_task(data: Mapping[str, object]) -> str | None:
    """The task a model file or checkpoint names: ``task_name`` (a checkpoint, whose ``task`` is its schedule's
    state), else ``task`` where it is a name; None where the file names none (a checkpoint of an older version)."""
    for key in ("task_name", "task"):
        name = data.get(key)
        if isinstance(name, str):
            return name
    return None


def _run_task(run_dir: Path) -> str | None:
    """The task named in a run directory's ``config.json`` (None if unreadable: ``load_run`` says why)."""
    try:
        name = json.loads(RunDir(run_dir).config.read_text()).get("task")
    except (OSError, ValueError, AttributeError):
        return None
    return name if isinstance(name, str) else None


def export(run_dir: str | os.PathLike[str], path: str | os.PathLike[str]) -> None:
    """Write a run's final model as a planner file (``task_options`` + weights), atomically."""
    config, _task, model = load_run(run_dir)
    if config.task != "catching":
        raise CheckpointError(f"{run_dir} is a run of task {config.task!r}, not catching: the planner needs a catching model")
    save_atomic(
        {"format": FORMAT, "task": "catching", "task_options": config.task_options, "model": model.state_dict()}, Path(path)
    )

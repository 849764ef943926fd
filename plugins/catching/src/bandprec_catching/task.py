"""The catching task (Sec. 5): sample throws, the model of Fig. 2, the loss of eq. 24, the schedule of Sec. 5.4."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

import bandprec
from bandprec import Kinematics, Task, Trajectory
from bandprec.tasks import PAPER_DYNAMICS_WEIGHTS, Option
from bandprec_catching import evaluation, loss
from bandprec_catching.ball import sample_throws
from bandprec_catching.geometry import CatchGeometry
from bandprec_catching.plan.networks import CatchingModel
from bandprec_catching.scene import BALL_FRAME, SceneConfig, robot

__all__ = ["CURVATURE", "MAX_KNOTS", "START", "Catching", "CatchingSchedule"]

#: The loss terms whose curvature the layer's H holds (``task_curvature``), and the names of their twins.
CURVATURE = {"position": "position_curvature", "velocity": "velocity_curvature", "rotation": "rotation_curvature"}

#: The default (and initial) start configuration: the ball centre at the middle of the target box
#: (1.0, 0.3, 0.05) m, the bat axis against the mean ball velocity (found by a small IK solve).
START = (-0.234, -0.487, 1.623, 1.092, -1.425, 0.0)


#: The longest trajectory a config may ask for (16 s at 125 Hz): bounds the trajectory network's last layer.
MAX_KNOTS = 2000
#: The most states the test grid may have.
MAX_TEST_STATES = 1_000_000


def _increasing(value: list[float]) -> str | None:
    """A range's problem: its ends out of order."""
    return None if value[0] < value[1] else f"must be increasing (low < high), got {list(value)}"


def _grid_size(value: list[int]) -> str | None:
    """The test grid's problem: too many states."""
    n = math.prod(value)
    return None if n <= MAX_TEST_STATES else f"has {n} states, more than {MAX_TEST_STATES}"


_NUMBER = Option(float)
_WEIGHT = Option(float, low=0.0)
#: SceneConfig's fields as options: the mount position, the bat offset, the positive radii and mass.
_SCENE = {
    "base_position": Option(list, length=3, item=_NUMBER),
    "bat_offset": _NUMBER,
    **{name: Option(float, above=0.0) for name in ("r_major", "r_minor", "r_ball", "ball_mass")},
}


def _scene_config(options: Mapping[str, Any]) -> SceneConfig:
    """The scene of the ``scene`` option (its keys are checked by the schema)."""
    return SceneConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in options.items()})


class CatchingSchedule(bandprec.Schedule):
    """Sec. 5.4's blending (erratum in docs/design.md): α_ṗ = α_b start at 0 and grow by ``blend_step`` after
    each step whose L_p < ``blend_threshold``, up to ``blend_max``; the catch-time network's learning rate
    follows (factor blend / blend_max), the learnable start's is ``start_lr_scale``. Its state: the blend."""

    def __init__(self, options: Mapping[str, Any]) -> None:
        self.options = options
        self.blend = 0.0

    def weights(self, step: int) -> dict[str, float]:
        w = {**PAPER_DYNAMICS_WEIGHTS, **{k: float(v) for k, v in self.options["weights"].items()}}
        w["velocity"] = w["balance"] = self.blend
        w.update({twin: w[term] for term, twin in CURVATURE.items()})
        return w

    def lr_factors(self, step: int) -> dict[str, float]:
        factors = {"catch_time": self.blend / float(self.options["blend_max"])}
        if self.options["learn_start"]:
            factors["start"] = float(self.options["start_lr_scale"])
        return factors

    def update(self, step: int, terms: Mapping[str, float]) -> None:
        if terms["position"] < float(self.options["blend_threshold"]):
            self.blend = min(float(self.options["blend_max"]), self.blend + float(self.options["blend_step"]))

    def state_dict(self) -> dict[str, Any]:
        return {"blend": self.blend}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.blend = float(state.get("blend", 0.0))


class Catching(Task):
    """A UR10 catches a ball in a torus bat and balances it until it stops (Sec. 5)."""

    description = "UR10 catches a thrown ball in a torus bat and keeps it balanced (the paper's Sec. 5)"
    default_options: Mapping[str, Any] = {
        "knots": 225,  # T = 1.8 s
        "velocity_factor": 0.3,  # c_v of eq. 17 (not given in the paper)
        "weights": {"position": 1000.0, "rotation": 33.0, "shoulder_lift": 100.0, "mount_clearance": 300.0},
        "blend_max": 10.0,  # α_ṗ, α_b grow by blend_step per step while L_p < blend_threshold
        "blend_step": 0.01,
        "blend_threshold": 0.002,
        "balance_fraction": 0.9,  # c_b of eq. 23
        "shoulder_lift_range": [-3.0, 0.3],  # rad, the footnote's self-collision limit
        # keep the forearm and wrists out of a cylinder around the pedestal (not in the paper)
        "mount_clearance": {
            "radius": 0.3, "height": 0.1, "frames": ["forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link"],
        },
        "fixed_catch_time": False,  # ablation: t_catch = t_base
        # learn the start configuration (the paper's voluntary parameter, Sec. 1.2) or keep it at START:
        # learning it loses in our runs with every recipe tried (docs/catching.md), so the default keeps START
        "learn_start": False,
        "start_lr_scale": 1.0,  # the start configuration's learning rate, relative to the networks'
        "test_grid": [5, 5, 4, 5, 4, 2],  # points per axis of the 6-D test grid (4000 states)
        # widen the training boxes by this fraction of their size on every side, so that the test grid's
        # faces lie inside the training distribution (docs/catching.md)
        "sample_margin": 0.1,
        "scene": {},  # SceneConfig fields to change, e.g. {"r_ball": 0.0375}
        # the Gauss–Newton curvature of the position, velocity and rotation terms (eqs. 16–18) in the
        # layer's H (curvature only: the gradient stays the torch loss's); false: H of the dynamics alone
        "task_curvature": True,
    }
    options_schema: Mapping[str, Option] = {
        "knots": Option(int, low=1, high=MAX_KNOTS),
        "velocity_factor": Option(float, low=0.0, high=1.0),
        # every task term needs a weight; the dynamics weights may be overridden (velocity and balance are blended)
        "weights": Option(dict, fields={
            **{k: _WEIGHT for k in ("position", "rotation", "shoulder_lift", "mount_clearance")},
            **{k: _WEIGHT for k in PAPER_DYNAMICS_WEIGHTS},
        }, optional=tuple(PAPER_DYNAMICS_WEIGHTS)),
        "blend_max": Option(float, above=0.0),
        "blend_step": Option(float, low=0.0),
        "blend_threshold": Option(float, low=0.0),
        "balance_fraction": Option(float, low=0.0, high=1.0),
        "shoulder_lift_range": Option(list, length=2, item=_NUMBER, check=_increasing),
        "mount_clearance": Option(dict, fields={
            "radius": Option(float, low=0.0), "height": _NUMBER, "frames": Option(list, item=Option(str)),
        }),
        "fixed_catch_time": Option(bool),
        "learn_start": Option(bool),
        "start_lr_scale": Option(float, low=0.0),
        "test_grid": Option(list, length=6, item=Option(int, low=1), check=_grid_size),
        "sample_margin": Option(float, low=0.0, high=0.5),
        "scene": Option(dict, fields=_SCENE, optional=True),
        "task_curvature": Option(bool),
    }
    # The paper's recipe (Sec. 5.4: plain SGD at 5e-4, × 0.9 every 100 steps, 8000 steps) trains with the
    # layer's default step control, but its learning rate has decayed to 7e-5 by step 2000, before the velocity
    # and balance terms are blended in (docs/catching.md; configs/catching_paper.json is that recipe). The default
    # decays × 0.9 every 300 steps over 6000 steps, and the velocity-limit term of training starts at 80 % of
    # q̇* instead of 90 % (eq. 10's c), a margin for the network's approximation error (the test loss keeps 90 %).
    #: eqs. 16–18, 23, the footnote's shoulder-lift term and the mount term
    term_units: Mapping[str, str] = {
        "position": "m²", "velocity": "m²/s²", "rotation": "m²/s²", "balance": "m²/s⁴", "shoulder_lift": "rad²",
        "mount_clearance": "m²",
    }
    default_train: Mapping[str, Any] = {
        "steps": 6000, "batch_size": 16, "optimizer": "SGD", "lr": 5e-4, "lr_decay": 0.9, "lr_decay_every": 300,
        "velocity_limit_fraction": 0.8,
    }

    def __init__(self, **options: Any) -> None:
        super().__init__(**options)
        self.scene = _scene_config(self.options["scene"])
        self._robot = robot(self.scene)
        self.kinematics = Kinematics(self._robot)
        self.frame = self.kinematics.frame_id(BALL_FRAME)
        self.knots = int(self.options["knots"])
        try:
            self.clearance_frames = [self.kinematics.frame_id(f) for f in self.options["mount_clearance"]["frames"]]
        except ValueError as exc:
            raise ValueError(f"task Catching: mount_clearance.frames: {exc}") from None

    @property
    def robot(self) -> bandprec.Robot:
        return self._robot

    @property
    def dt(self) -> float:
        return 0.008

    @property
    def geometry(self) -> CatchGeometry:
        """What the refinements and the evaluation need of the task (:mod:`~bandprec_catching.geometry`)."""
        return CatchGeometry(self._robot, self.kinematics, self.frame, self.dt, self.knots, self.scene)

    def sample(self, batch: int, generator: torch.Generator) -> torch.Tensor:
        return sample_throws(batch, generator, float(self.options["sample_margin"]))

    def build_model(self) -> nn.Module:
        return CatchingModel(
            self.knots,
            torch.tensor(START, dtype=torch.float64),
            fixed_catch_time=bool(self.options["fixed_catch_time"]),
            learn_start=bool(self.options["learn_start"]),
        )

    def loss_terms(self, inputs: torch.Tensor, trajectory: Trajectory, q_out: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.task_terms(trajectory, q_out)

    def task_terms(self, trajectory: Trajectory, q_out: torch.Tensor, *, exact: bool = False) -> dict[str, torch.Tensor]:
        """The unweighted terms of eq. 24 and the footnote's and mount terms on ``q_out``; ``exact``: the
        balance term's gradient also flows through the reaction force (``loss.balance``)."""
        start = trajectory.q_start if trajectory.q_start.ndim == 2 else trajectory.q_start[:, 1]
        x = trajectory.extras
        terms = loss.catch_terms(self.kinematics, self.frame, q_out, start, x, self.dt, float(self.options["velocity_factor"]))
        terms["balance"] = loss.balance(
            self.kinematics, self.frame, q_out, start, x["t_catch"], self.dt,
            self.scene.cos_theta_max, float(self.options["balance_fraction"]), exact=exact,
        )
        low, high = self.options["shoulder_lift_range"]
        terms["shoulder_lift"] = loss.shoulder_lift(q_out, float(low), float(high))
        clear = self.options["mount_clearance"]
        terms["mount_clearance"] = loss.mount_clearance(
            self.kinematics, self.clearance_frames, q_out,
            self.scene.base_position, float(clear["radius"]), float(clear["height"]),
        )
        return terms

    def task_residuals(self) -> list[bandprec.Residual]:
        """Curvature-only twins of eqs. 16–18 (``task_curvature``): the layer's H becomes the
        Gauss–Newton matrix of the dynamics and of these task terms; √2 turns ½‖r‖² into ‖·‖²."""
        if not self.options["task_curvature"]:
            return []
        common = {"time": "t_catch", "scale": float(np.sqrt(2.0)), "gradient": False}
        return [
            bandprec.FramePosition(BALL_FRAME, name=CURVATURE["position"], target="p_catch", **common),
            bandprec.FrameVelocity(
                BALL_FRAME, name=CURVATURE["velocity"], target="v_catch",
                target_scale=float(self.options["velocity_factor"]), **common,
            ),
            bandprec.FrameAxis(BALL_FRAME, name=CURVATURE["rotation"], target="v_catch", target_scale=-1.0, **common),
        ]

    def schedule(self) -> CatchingSchedule:
        """The blending of Sec. 5.4 and the groups' learning-rate factors (:class:`CatchingSchedule`)."""
        return CatchingSchedule(self.options)

    def test_weights(self) -> dict[str, float]:
        """The weights of the reported test loss: α_ṗ = α_b = 10 (Sec. 5.5)."""
        w = self.schedule().weights(1)
        w["velocity"] = w["balance"] = 10.0
        w.update({twin: w[term] for term, twin in CURVATURE.items()})
        return w

    def param_groups(self, model: nn.Module) -> list[dict[str, Any]]:
        """The trajectory network, the learnable start configuration (``start_lr_scale``) and the
        catch-time network (held back by the schedule, :class:`CatchingSchedule`)."""
        timing = list(model.catch_time.parameters())
        start = [model.q0] if isinstance(model.q0, nn.Parameter) else []
        ids = {id(p) for p in timing + start}
        rest = [p for p in model.parameters() if id(p) not in ids]
        groups = [{"params": rest, "name": "trajectory"}]
        if start:
            groups.append({"params": start, "name": "start"})
        return groups + [{"params": timing, "name": "catch_time"}]

    def log_values(self, model: nn.Module) -> dict[str, float]:
        """The learned start configuration (``q0_0`` … ``q0_5``, rad), to follow its drift."""
        if not isinstance(model.q0, nn.Parameter):
            return {}
        return {f"q0_{j}": float(v) for j, v in enumerate(model.q0.detach())}

    def test_inputs(self) -> torch.Tensor:
        """A regular grid over the 6-D box of target states, traced back 1 s (``test_grid`` points per axis)."""
        from bandprec_catching.ball import TARGET_POSITION_BOX, TARGET_VELOCITY_BOX, TRACE_BACK, flight

        axes = [
            torch.linspace(lo, hi, int(n), dtype=torch.float64)
            for (lo, hi), n in zip(TARGET_POSITION_BOX + TARGET_VELOCITY_BOX, self.options["test_grid"])
        ]
        target = torch.cartesian_prod(*axes)
        p0, v0 = flight(target[:, :3], target[:, 3:], torch.full((len(target),), -TRACE_BACK, dtype=torch.float64))
        return torch.cat([p0, v0], 1)

    @torch.no_grad()
    def evaluate(self, model: nn.Module, inputs: torch.Tensor) -> dict[str, float]:
        return evaluation.evaluate(self, model, inputs)

    def limit_ratios(self, trajectory: Trajectory) -> tuple[np.ndarray, np.ndarray]:
        return bandprec.tasks.metrics.limit_ratios(self._robot, self.dt, trajectory.q, trajectory.q_start)

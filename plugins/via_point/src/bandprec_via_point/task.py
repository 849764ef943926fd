"""The via-point task: start at rest, the tool through a via point p1 at t1, at rest at a goal p2 at T·Δt."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

import bandprec
from bandprec import Kinematics, Task, Trajectory
from bandprec.residuals.frame_terms import time_knots
from bandprec.tasks.options import Option
from bandprec_via_point.arms import ARMS
from bandprec_via_point.problem import InstanceProblem, at_time, position_limit_ratios

__all__ = ["ACTIVATIONS", "MAX_HIDDEN", "MAX_KNOTS", "ViaPoint", "ViaPointNet"]

#: Bounds of the network's size (its last layer is hidden × knots·D), as reaching's.
MAX_KNOTS, MAX_HIDDEN = 2000, 2048
#: The activations of the option ``activation``.
ACTIVATIONS: dict[str, type[nn.Module]] = {"silu": nn.SiLU, "tanh": nn.Tanh, "leaky_relu": nn.LeakyReLU}


class ViaPointNet(nn.Module):
    """Task input [p1, p2] → trajectory: an MLP on both points scaled to [-1, 1]³ by their boxes, added to the
    (fixed) start. ``extras`` carry the targets and times, the data of the curvature twins."""

    def __init__(
        self, knots: int, hidden: int, start: torch.Tensor, low: torch.Tensor, high: torch.Tensor,
        activation: type[nn.Module], via_time: float, goal_time: float,
    ) -> None:
        super().__init__()
        self.knots, self.dof = knots, len(start)
        self.via_time, self.goal_time = float(via_time), float(goal_time)
        self.register_buffer("start", start.clone())
        self.register_buffer("centre", (low + high) / 2)  # [6]: both boxes
        self.register_buffer("scale", (high - low) / 2)
        self.net = nn.Sequential(
            nn.Linear(6, hidden), activation(), nn.Linear(hidden, hidden), activation(), nn.Linear(hidden, knots * self.dof),
        )
        nn.init.zeros_(self.net[-1].weight)  # start from "stay at the start"
        nn.init.zeros_(self.net[-1].bias)
        self.to(torch.float64)

    def forward(self, inputs: torch.Tensor) -> Trajectory:
        b = len(inputs)
        q = self.start + self.net((inputs - self.centre) / self.scale).view(b, self.knots, self.dof)
        extras = {
            "via": inputs[:, :3], "goal": inputs[:, 3:6],
            "t_via": torch.full((b,), self.via_time, dtype=q.dtype), "t_goal": torch.full((b,), self.goal_time, dtype=q.dtype),
        }
        return Trajectory(q=q, q_start=self.start.expand(b, self.dof), extras=extras)


def _weights() -> Option:
    return Option(dict, fields=dict.fromkeys(bandprec.tasks.PAPER_DYNAMICS_WEIGHTS, Option(float, low=0.0)))


class ViaPoint(Task):
    """Pass the tool frame through a via point p1 at ``via_time`` and stop at rest at a goal p2 at the end."""

    description = "a robot passes its tool through a via point and stops at rest at a goal (ur10, panda, kinova)"
    default_options = {
        "robot": "ur10",  # ur10 | panda | kinova; the start pose and the two boxes go with it (arms.ARMS)
        "frame": None,  # the tool frame; None: the robot's (tool0, panda_hand_tcp, j2s6s200_end_effector)
        "knots": 150,  # T: 1.2 s at 125 Hz
        "via_time": None,  # t1 in s, inside (0, T·Δt); None: mid-time, T·Δt/2
        "hidden": 256,
        "activation": "silu",
        "position_weight": 1.0e4,  # the weight of "via" and "goal" (and of their curvature twins)
        # α_τ, α_τ*, α_q̇*: reaching's (the paper's 1, 1, 5 with stronger limit terms)
        "dynamics_weights": {"torque": 1.0, "torque_limit": 30.0, "velocity_limit": 50.0},
        "braking_knots": 25,  # TerminalBraking over the last knots (0: none; at most all of them)
        "braking_weight": 10.0,
        "task_curvature": True,  # FramePosition curvature-only twins of "via" and "goal" in the layer's H
        "test_grid": [3, 2],  # test set: the n³ grid of the via box × the m³ grid of the goal box
        "sample_margin": 0.1,  # training points from the boxes widened by this fraction of their size per side
    }
    options_schema = {
        "robot": Option(str, choices=tuple(sorted(ARMS))),
        "frame": Option(str, none=True),
        "knots": Option(int, low=2, high=MAX_KNOTS),
        "via_time": Option(float, above=0.0, none=True),
        "hidden": Option(int, low=1, high=MAX_HIDDEN),
        "activation": Option(str, choices=tuple(ACTIVATIONS)),
        "position_weight": Option(float, low=0.0),
        "dynamics_weights": _weights(),
        "braking_knots": Option(int, low=0, high=MAX_KNOTS),
        "braking_weight": Option(float, low=0.0),
        "task_curvature": Option(bool),
        "test_grid": Option(list, length=2, item=Option(int, low=1, high=10)),
        "sample_margin": Option(float, low=0.0, high=0.5),
    }
    default_train = {"steps": 5000, "lr": 3e-3, "lr_schedule": "cosine", "batch_size": 16}
    term_units = {"via": "m²", "goal": "m²"}

    def __init__(self, **options: object) -> None:
        super().__init__(**options)  # options first: they choose the robot (Task.robot reads self._robot)
        self.arm = ARMS[self.options["robot"]]
        self._robot = self.arm.robot()
        self.kinematics = Kinematics(self._robot)
        self.frame_name = str(self.options["frame"] or self.arm.frame)
        if not self._robot.model.existFrame(self.frame_name):
            raise bandprec.ConfigError(f"task ViaPoint: frame {self.frame_name!r} is no frame of the {self._robot.name}")
        self.frame = self.kinematics.frame_id(self.frame_name)
        self.knots = int(self.options["knots"])
        self.goal_time = self.knots * self.dt
        via = self.options["via_time"]
        self.via_time = self.goal_time / 2 if via is None else float(via)
        if not 0.0 < self.via_time < self.goal_time:
            raise bandprec.ConfigError(
                f"task ViaPoint: via_time must lie inside the trajectory (0, {self.goal_time:g}) s, got {self.via_time:g}"
            )
        k, frac = time_knots(np.array([self.via_time]), self.dt, self.knots)
        self.via_knot, self.via_frac = int(k[0]), float(frac[0])  # eq. 4: q(t1) between knots k and k + 1
        self.low = torch.tensor([b[0] for b in self.arm.via_box + self.arm.goal_box], dtype=torch.float64)
        self.high = torch.tensor([b[1] for b in self.arm.via_box + self.arm.goal_box], dtype=torch.float64)
        margin = float(self.options["sample_margin"])
        self.sample_low = self.low - margin * (self.high - self.low)
        self.sample_high = self.high + margin * (self.high - self.low)
        self.start = torch.tensor(self.arm.start, dtype=torch.float64)

    # -- the contract -----------------------------------------------------------------
    def sample(self, batch: int, generator: torch.Generator) -> torch.Tensor:
        u = torch.rand(batch, 6, generator=generator, dtype=torch.float64)
        return self.sample_low + u * (self.sample_high - self.sample_low)

    def build_model(self) -> nn.Module:
        return ViaPointNet(
            self.knots, int(self.options["hidden"]), self.start, self.low, self.high,
            ACTIVATIONS[self.options["activation"]], self.via_time, self.goal_time,
        )

    def loss_terms(self, inputs: torch.Tensor, trajectory: Trajectory, q_out: torch.Tensor) -> dict[str, torch.Tensor]:
        via, goal = self.positions(q_out, trajectory.q_start)
        return {"via": (via - inputs[:, :3]).square().sum(-1), "goal": (goal - inputs[:, 3:6]).square().sum(-1)}

    def positions(self, q: torch.Tensor, q_start: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The tool's positions ``[B, 3]`` at t1 (q(t1) by eq. 4) and at the end (q_T)."""
        q0 = q_start[:, -1] if q_start.ndim == 3 else q_start
        q_via = at_time(q, q0, self.via_knot, self.via_frac)
        p = self.kinematics.position(torch.stack([q_via, q[:, -1]], dim=1), self.frame)
        return p[:, 0], p[:, 1]

    # -- the layer's extra terms and the weights ---------------------------------------
    def _braking(self) -> list[bandprec.Residual]:
        n = min(int(self.options["braking_knots"]), self.knots)  # at most the whole trajectory
        return [bandprec.TerminalBraking(knots=n)] if n else []

    def _frame_terms(self, gradient: bool) -> list[bandprec.Residual]:
        suffix = "" if gradient else "_curvature"
        return [bandprec.FramePosition(self.frame_name, name=f"{name}{suffix}", time=f"t_{name}", target=name,
                                       scale=math.sqrt(2.0), gradient=gradient) for name in ("via", "goal")]

    def task_residuals(self) -> list[bandprec.Residual]:
        """The braking term (the library's dynamics terms stay the default) and, with ``task_curvature``, the via
        and goal terms' curvature-only twins, whose data are the model's ``extras``."""
        return self._braking() + (self._frame_terms(False) if self.options["task_curvature"] else [])

    def _weights(self) -> dict[str, float]:
        w = {k: float(v) for k, v in self.options["dynamics_weights"].items()}
        w["via"] = w["goal"] = float(self.options["position_weight"])
        if self.options["braking_knots"]:
            w["terminal_braking"] = float(self.options["braking_weight"])
        return w

    def schedule(self) -> bandprec.Schedule:
        """Constant weights: the dynamics', the braking term's, the via and goal terms' and their twins'."""
        w = self._weights()
        if self.options["task_curvature"]:
            w["via_curvature"], w["goal_curvature"] = w["via"], w["goal"]
        return bandprec.Schedule(w)

    def instance_problem(
        self, inputs: torch.Tensor, initial: torch.Tensor | None = None, limits: str = "penalty", fraction: float = 1.0,
    ) -> InstanceProblem:
        """The same loss for per-instance optima (:func:`bandprec.solve`): one trajectory per row of ``inputs``
        ``[B, 6]``, from ``initial`` ``[B, T, D]`` (default: resting at the start). ``limits``: "penalty", the
        paper's soft limits of a run with ``limits: penalty``; "constraints", the effort with the robot's limits
        as constraints at ``fraction`` of each (a run with ``limits: constraints``)."""
        if limits not in ("penalty", "constraints"):
            raise ValueError(f"limits must be penalty or constraints, got {limits!r}")
        inputs = torch.as_tensor(inputs, dtype=torch.float64)
        b = len(inputs)
        dynamics = self.residuals()
        constraints: list[bandprec.Bound] = []
        if dynamics is None and limits == "constraints":
            dynamics, constraints = [bandprec.TorqueEffort()], bandprec.default_bounds(fraction)
        dynamics = bandprec.default_residuals() if dynamics is None else list(dynamics)
        q = self.start.expand(b, self.knots, self._robot.dof) if initial is None else initial
        data = {
            "via": inputs[:, :3].numpy().copy(), "goal": inputs[:, 3:6].numpy().copy(),
            "t_via": np.full(b, self.via_time), "t_goal": np.full(b, self.goal_time),
        }
        return InstanceProblem(
            self._robot, self.dt, np.array(q.detach().numpy(), dtype=np.float64),
            self.start.expand(b, self._robot.dof).numpy().copy(), dynamics + self._braking() + self._frame_terms(True),
            self._weights(), data, constraints,
        )

    # -- evaluation ---------------------------------------------------------------------
    def test_inputs(self) -> torch.Tensor:
        """The n³ grid of the via box × the m³ grid of the goal box (``test_grid`` [n, m])."""
        n, m = (int(v) for v in self.options["test_grid"])
        via = torch.cartesian_prod(*(torch.linspace(lo, hi, n, dtype=torch.float64) for lo, hi in self.arm.via_box))
        goal = torch.cartesian_prod(*(torch.linspace(lo, hi, m, dtype=torch.float64) for lo, hi in self.arm.goal_box))
        via, goal = via.reshape(-1, 3), goal.reshape(-1, 3)
        return torch.cat([via.repeat_interleave(len(goal), 0), goal.repeat(len(via), 1)], dim=1)

    def errors(self, q: torch.Tensor | np.ndarray, inputs: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """The via and goal errors ``[B]`` in mm of trajectories ``q`` ``[B, T, D]`` that start at rest at the start."""
        q = torch.as_tensor(q, dtype=torch.float64)
        with torch.no_grad():
            via, goal = self.positions(q, self.start.expand(len(q), -1))
        return ((via - inputs[:, :3]).norm(dim=-1).numpy() * 1e3, (goal - inputs[:, 3:6]).norm(dim=-1).numpy() * 1e3)

    def metrics(self, q: torch.Tensor | np.ndarray, inputs: torch.Tensor) -> dict[str, float]:
        """Errors (mean, p95, max in mm) and limit ratios (max; plans over a limit) of trajectories ``q``."""
        q = torch.as_tensor(q, dtype=torch.float64)
        start = self.start.expand(len(q), -1)
        via, goal = self.errors(q, inputs)
        torque, velocity = bandprec.tasks.metrics.limit_ratios(self._robot, self.dt, q, start)
        position = position_limit_ratios(self._robot, q)
        end_velocity = (q[:, -1] - q[:, -2]).abs().max(-1).values.numpy() / self.dt  # rad/s, the last step
        out: dict[str, float] = {"test_inputs": float(len(inputs))}
        for name, e in (("via", via), ("goal", goal)):
            out |= {f"{name}_error_mean_mm": float(e.mean()), f"{name}_error_p95_mm": float(np.percentile(e, 95)),
                    f"{name}_error_max_mm": float(e.max())}
        for name, r in (("torque", torque), ("velocity", velocity), ("position", position)):
            out |= {f"max_{name}_ratio": float(r.max()), f"{name}_limit_exceeded": float((r > 1).sum())}
        out["end_velocity_max"] = float(end_velocity.max())
        return out

    @torch.no_grad()
    def evaluate(self, model: nn.Module, inputs: torch.Tensor) -> dict[str, float]:
        return self.metrics(model(inputs).q, inputs)

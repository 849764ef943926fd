"""Reaching: a UR10 starts at rest, brings its tool to a target and stops there.

The smallest complete bandprec task, and the worked example of docs/plugins.md. The task
input is the target position p* (and, with ``orientation``, a tool axis direction); the
network maps it to the whole trajectory, added to a learnable start configuration q_0
(a voluntary task parameter, paper Sec. 1.2). The task loss is the squared distance of
the tool frame to p* at every knot from ``reach_time`` to the end (the robot holds it).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

import bandprec
from bandprec import Kinematics, Task, Trajectory
from bandprec.tasks.options import Option

__all__ = ["ARMS", "MAX_HIDDEN", "MAX_KNOTS", "Arm", "Reaching", "ReachingNet"]

#: Bounds of the network's size (its last layer is hidden × knots·D): 16 s at 125 Hz, 2048 units.
MAX_KNOTS, MAX_HIDDEN = 2000, 2048
#: The activations of the option ``activation``.
ACTIVATIONS: dict[str, type[nn.Module]] = {"silu": nn.SiLU, "tanh": nn.Tanh, "leaky_relu": nn.LeakyReLU}

#: A start pose with the tool pointing down, in front of the robot.
START = (0.0, -1.2, 1.6, -1.97, -1.57, 0.0)
#: The target box in the robot's base frame (m): x, y, z ranges.
BOX = ((0.6, 0.9), (-0.15, 0.45), (0.2, 0.5))
DOWN = (0.0, 0.0, -1.0)


@dataclass(frozen=True)
class Arm:
    """A robot the task can use: its constructor, tool frame, start pose and target box."""

    robot: Callable[[], bandprec.Robot]
    frame: str
    start: tuple[float, ...]
    box: tuple[tuple[float, float], ...]


#: The UR10 (the default) and the 7-joint Franka Emika Panda (its "ready" pose, a box in front within reach).
ARMS = {
    "ur10": Arm(bandprec.model.robots.ur10, "tool0", START, BOX),
    "panda": Arm(
        bandprec.model.robots.panda, "panda_hand_tcp", (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785),
        ((0.35, 0.6), (-0.25, 0.25), (0.2, 0.5)),
    ),
}


class ReachingNet(nn.Module):
    """Task input → trajectory: an MLP on the target scaled to [-1, 1]³, added to the learnable start q_0."""

    def __init__(
        self,
        knots: int,
        inputs: int,
        hidden: int,
        start: torch.Tensor,
        low: torch.Tensor,
        high: torch.Tensor,
        activation: type[nn.Module] = nn.SiLU,
        reach_time: float = 0.0,
    ):
        super().__init__()
        self.knots, self.dof = knots, len(start)
        self.reach_time = float(reach_time)  # s: the knot the target is reached at (data for the curvature term)
        self.q0 = nn.Parameter(start.clone())
        self.register_buffer("centre", (low + high) / 2)
        self.register_buffer("scale", (high - low) / 2)
        self.net = nn.Sequential(
            nn.Linear(inputs, hidden), activation(), nn.Linear(hidden, hidden), activation(),
            nn.Linear(hidden, knots * self.dof),
        )
        nn.init.zeros_(self.net[-1].weight)  # start from "stay at q_0"
        nn.init.zeros_(self.net[-1].bias)
        self.to(torch.float64)

    def forward(self, inputs: torch.Tensor) -> Trajectory:
        x = torch.cat([(inputs[:, :3] - self.centre) / self.scale, inputs[:, 3:]], dim=1)
        q = self.q0 + self.net(x).view(-1, self.knots, self.dof)
        extras = {"target": inputs[:, :3], "t_reach": torch.full((len(inputs),), self.reach_time, dtype=q.dtype)}
        return Trajectory(q=q, q_start=self.q0.expand(len(inputs), self.dof), extras=extras)


class Reaching(Task):
    """Reach a target position (optionally with the tool axis along a direction) and hold it."""

    description = "UR10 reaches a sampled target at a given time and stops there (the minimal example)"
    default_options = {
        "knots": 150,  # T: 1.2 s at 125 Hz
        "reach_time": None,  # s; the target must be held from here to the end (None: the last knot only)
        "orientation": False,  # also align the tool's z axis with a sampled direction near "down"
        "hidden": 256,
        "activation": "silu",  # silu | tanh | leaky_relu: smooth activations fit the smooth IK map better
        "position_weight": 1.0e4,
        # α_τ, α_τ*, α_q̇*: the paper's 1, 1, 5 with stronger limit terms (α_p is 10× the paper's)
        "dynamics_weights": {"torque": 1.0, "torque_limit": 30.0, "velocity_limit": 50.0},
        "orientation_weight": 10.0,
        "robot": "ur10",  # ur10 | panda (7 joints); the start pose and target box go with it (ARMS)
        "frame": None,  # the tool frame; None: the robot's (tool0, panda_hand_tcp)
        # the Gauss–Newton curvature of the position term in the layer's H (curvature only; with reach_time None)
        "task_curvature": True,
        "test_grid": 5,  # test set: test_grid³ targets on a regular grid over the box
        # training targets come from the box widened by this fraction of its size on every side, so that
        # the test grid's faces and corners (98 of its 125 targets) lie inside the training distribution
        "sample_margin": 0.1,
    }
    options_schema = {
        "knots": Option(int, low=1, high=MAX_KNOTS),
        "reach_time": Option(float, above=0.0, none=True),
        "orientation": Option(bool),
        "hidden": Option(int, low=1, high=MAX_HIDDEN),
        "activation": Option(str, choices=tuple(ACTIVATIONS)),
        "position_weight": Option(float, low=0.0),
        "dynamics_weights": Option(dict, fields=dict.fromkeys(bandprec.tasks.PAPER_DYNAMICS_WEIGHTS, Option(float, low=0.0))),
        "orientation_weight": Option(float, low=0.0),
        "robot": Option(str, choices=tuple(sorted(ARMS))),
        "frame": Option(str, none=True),
        "task_curvature": Option(bool),
        "test_grid": Option(int, low=1, high=100),
        "sample_margin": Option(float, low=0.0, high=0.5),
    }
    # Plain SGD on the preconditioned gradient with the layer's default step control (no damping) and the
    # position term's curvature in H; a cosine decay to 0 settles the last millimetres. (lr 1e-2 is unstable
    # with this network: docs/benchmarks.md.)
    default_train = {"steps": 5000, "lr": 3e-3, "lr_schedule": "cosine", "batch_size": 16}
    term_units = {"position": "m²"}  # the orientation term compares unit vectors: no unit

    def __init__(self, **options: object) -> None:
        super().__init__(**options)  # options first: they choose the robot (Task.robot reads self._robot)
        self.arm = ARMS[self.options["robot"]]
        self._robot = self.arm.robot()
        self.kinematics = Kinematics(self._robot)
        self.frame_name = str(self.options["frame"] or self.arm.frame)
        self.frame = self.kinematics.frame_id(self.frame_name)
        self.knots = int(self.options["knots"])
        reach = self.options["reach_time"]
        self.reach_knot = self.knots if reach is None else round(float(reach) / self.dt)
        if not 1 <= self.reach_knot <= self.knots:
            raise ValueError(f"reach_time must lie within the trajectory (0, {self.knots * self.dt:g}] s")
        self.low = torch.tensor([b[0] for b in self.arm.box], dtype=torch.float64)
        self.high = torch.tensor([b[1] for b in self.arm.box], dtype=torch.float64)
        margin = float(self.options["sample_margin"])
        self.sample_low = self.low - margin * (self.high - self.low)
        self.sample_high = self.high + margin * (self.high - self.low)

    @property
    def input_size(self) -> int:
        return 6 if self.options["orientation"] else 3

    def _directions(self, u: torch.Tensor) -> torch.Tensor:
        """Unit vectors within 30° of "down" from uniform numbers u ``[N, 2]``."""
        cos_max = math.cos(math.radians(30.0))
        cos_t = 1 - u[:, 0] * (1 - cos_max)
        sin_t = torch.sqrt(1 - cos_t**2)
        phi = 2 * math.pi * u[:, 1]
        return torch.stack([sin_t * torch.cos(phi), sin_t * torch.sin(phi), -cos_t], dim=1)

    def sample(self, batch: int, generator: torch.Generator) -> torch.Tensor:
        u = torch.rand(batch, 3, generator=generator, dtype=torch.float64)
        target = self.sample_low + u * (self.sample_high - self.sample_low)
        if not self.options["orientation"]:
            return target
        return torch.cat([target, self._directions(torch.rand(batch, 2, generator=generator, dtype=torch.float64))], 1)

    def build_model(self) -> nn.Module:
        start = torch.tensor(self.arm.start, dtype=torch.float64)
        return ReachingNet(
            self.knots, self.input_size, int(self.options["hidden"]), start, self.low, self.high,
            ACTIVATIONS[self.options["activation"]], reach_time=self.reach_knot * self.dt,
        )

    def loss_terms(self, inputs: torch.Tensor, trajectory: Trajectory, q_out: torch.Tensor) -> dict[str, torch.Tensor]:
        hold = q_out[:, self.reach_knot - 1 :]  # knots reach_knot..T
        position, rotation = self.kinematics.placement(hold, self.frame)
        terms = {"position": (position - inputs[:, None, :3]).square().sum(-1).mean(1)}
        if self.options["orientation"]:
            terms["orientation"] = (rotation[..., 2] - inputs[:, None, 3:]).square().sum(-1).mean(1)
        return terms

    def task_residuals(self) -> list[bandprec.Residual]:
        """The position term's curvature-only twin at the last knot (``task_curvature``, reach_time None)."""
        if not self.options["task_curvature"] or self.reach_knot != self.knots:
            return []
        return [bandprec.FramePosition(
            self.frame_name, name="position_curvature", time="t_reach", target="target", scale=math.sqrt(2.0),
            gradient=False,
        )]

    def schedule(self) -> bandprec.Schedule:
        """Constant weights: the dynamics weights, the position's (and its curvature twin's), the orientation's."""
        w = {k: float(v) for k, v in self.options["dynamics_weights"].items()}
        w["position"] = float(self.options["position_weight"])
        w["position_curvature"] = w["position"]
        if self.options["orientation"]:
            w["orientation"] = float(self.options["orientation_weight"])
        return bandprec.Schedule(w)

    def test_inputs(self) -> torch.Tensor:
        n = int(self.options["test_grid"])
        axes = [torch.linspace(lo, hi, n, dtype=torch.float64) for lo, hi in self.arm.box]
        targets = torch.cartesian_prod(*axes)
        if not self.options["orientation"]:
            return targets
        g = torch.Generator().manual_seed(12345)  # fixed directions for the test set
        return torch.cat([targets, self._directions(torch.rand(len(targets), 2, generator=g, dtype=torch.float64))], 1)

    @torch.no_grad()
    def evaluate(self, model: nn.Module, inputs: torch.Tensor) -> dict[str, float]:
        traj = model(inputs)
        position, rotation = self.kinematics.placement(traj.q[:, self.reach_knot - 1 :], self.frame)
        error = (position - inputs[:, None, :3]).norm(dim=-1)  # [N, hold knots]
        at_reach, worst = error[:, 0].numpy() * 1e3, error.max(dim=1).values.numpy() * 1e3
        torque, velocity = bandprec.tasks.metrics.limit_ratios(self._robot, self.dt, traj.q, traj.q_start)
        metrics = {
            "test_targets": float(len(inputs)),
            "position_error_mean_mm": float(at_reach.mean()),
            "position_error_p95_mm": float(np.percentile(at_reach, 95)),
            "position_error_max_mm": float(at_reach.max()),
            "hold_error_max_mm": float(worst.max()),
            "torque_limit_exceeded": float((torque > 1).sum()),
            "velocity_limit_exceeded": float((velocity > 1).sum()),
            "max_torque_ratio": float(torque.max()),
            "max_velocity_ratio": float(velocity.max()),
        }
        if self.options["orientation"]:
            cos = (rotation[:, 0, :, 2] * inputs[:, 3:]).sum(-1).clamp(-1, 1)
            metrics["axis_error_mean_deg"] = float(torch.rad2deg(torch.acos(cos)).mean())
        return metrics

"""The smallest complete bandprec task plugin, the worked example of docs/plugins.md.

The task input is a target point; the network maps it to a whole UR10 trajectory that starts at rest at
``HOME``; the task loss is the tool's squared distance to the target at the last knot. Three methods and a
constructor are all a task needs: the schedule, the test set and the evaluation are bandprec's defaults.
"""

from __future__ import annotations

import torch
from torch import nn

import bandprec

__all__ = ["HOME", "Minimal", "MinimalNet"]

#: The start configuration (rad), the tool pointing down in front of the robot.
HOME = torch.tensor([0.0, -1.2, 1.6, -1.97, -1.57, 0.0], dtype=torch.float64)


class MinimalNet(nn.Module):
    """Target ↦ trajectory: a small MLP whose output is added to the start configuration."""

    def __init__(self, knots: int, hidden: int) -> None:
        super().__init__()
        self.knots = knots
        self.net = nn.Sequential(nn.Linear(3, hidden), nn.Tanh(), nn.Linear(hidden, knots * 6)).to(torch.float64)
        nn.init.zeros_(self.net[-1].weight)  # start from "stay at HOME"
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, target: torch.Tensor) -> bandprec.Trajectory:
        q = HOME + self.net(target).view(-1, self.knots, 6)
        return bandprec.Trajectory(q=q, q_start=HOME.expand(len(target), 6))


class Minimal(bandprec.Task):
    """Bring the UR10's tool to a sampled target by the last knot."""

    description = "UR10 brings its tool to a target (the smallest plugin, docs/plugins.md)"
    default_options = {"knots": 50, "hidden": 64}
    options_schema = {"knots": bandprec.tasks.Option(int, low=2, high=500), "hidden": bandprec.tasks.Option(int, low=1)}
    term_weights = {"position": 1e3}  # with the paper's dynamics weights: the default, constant schedule
    term_units = {"position": "m²"}

    def __init__(self, **options: object) -> None:
        super().__init__(bandprec.model.robots.ur10(), 0.008, **options)
        self.kinematics = bandprec.Kinematics(self.robot)

    def sample(self, batch: int, generator: torch.Generator) -> torch.Tensor:
        low = torch.tensor([0.6, -0.2, 0.2], dtype=torch.float64)
        return low + torch.rand(batch, 3, generator=generator, dtype=torch.float64) * 0.3

    def build_model(self) -> nn.Module:
        return MinimalNet(self.options["knots"], self.options["hidden"])

    def loss_terms(
        self, inputs: torch.Tensor, trajectory: bandprec.Trajectory, q_out: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        tool = self.kinematics.position(q_out[:, -1], "tool0")
        return {"position": (tool - inputs).square().sum(-1)}

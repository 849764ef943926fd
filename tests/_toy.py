"""A tiny task on the real UR10 for trainer and CLI tests: short trajectories, a small MLP."""

from __future__ import annotations

import torch
from torch import nn

import bandprec
from bandprec import Task, Trajectory

HOME = torch.tensor([0.0, -1.2, 1.6, -1.97, -1.57, 0.0], dtype=torch.float64)


class ToyNet(nn.Module):
    def __init__(self, knots: int) -> None:
        super().__init__()
        self.knots = knots
        self.q0 = nn.Parameter(HOME.clone())
        self.net = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, knots * 6)).to(torch.float64)

    def forward(self, x: torch.Tensor) -> Trajectory:
        return Trajectory(self.q0 + 0.01 * self.net(x).view(-1, self.knots, 6), self.q0.expand(len(x), 6))


class ToySchedule(bandprec.Schedule):
    """A weight that grows by 0.5 after every step: schedule state that must survive a resume."""

    def __init__(self):
        self.blend = 0.0

    def weights(self, step):
        return {**bandprec.tasks.PAPER_DYNAMICS_WEIGHTS, "position": 10.0 + self.blend}

    def update(self, step, terms):
        self.blend += 0.5

    def state_dict(self):
        return {"blend": self.blend}

    def load_state_dict(self, state):
        self.blend = float(state["blend"])


class Toy(Task):
    """Bring the tool to a target at the last knot; schedules a weight to test task state."""

    description = "toy task for tests"
    default_options = {"knots": 6}
    default_train = {"steps": 4, "workers": 0, "lr": 1e-4, "checkpoint_every": 2}

    def __init__(self, **options):
        super().__init__(bandprec.model.robots.ur10(), 0.008, **options)
        self.kin = bandprec.Kinematics(self.robot)
        self.last_schedule: ToySchedule | None = None

    def sample(self, batch, generator):
        return torch.tensor([0.8, 0.1, 0.4], dtype=torch.float64) + 0.05 * torch.rand(
            batch, 3, generator=generator, dtype=torch.float64
        )

    def build_model(self):
        return ToyNet(self.options["knots"])

    def loss_terms(self, inputs, trajectory, q_out):
        p = self.kin.position(q_out[:, -1], "tool0")
        return {"position": (p - inputs).square().sum(-1)}

    def schedule(self):
        self.last_schedule = ToySchedule()  # for tests that look at the run's schedule state
        return self.last_schedule

    @property
    def blend(self) -> float:
        """The blend of the run's schedule (tests use it to tell the steps apart)."""
        return self.last_schedule.blend

    def test_inputs(self):
        return torch.tensor([[0.8, 0.1, 0.4], [0.82, 0.12, 0.42]], dtype=torch.float64)

    def evaluate(self, model, inputs):
        with torch.no_grad():
            traj = model(inputs)
            err = (self.kin.position(traj.q[:, -1], "tool0") - inputs).norm(dim=-1)
        return {"error_mean_mm": float(err.mean()) * 1e3}

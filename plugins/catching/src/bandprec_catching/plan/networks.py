"""The two networks of Sec. 5.3 and the model that chains them: ball state → (t_catch, trajectory)."""

from __future__ import annotations

import torch
from torch import nn

from bandprec import Trajectory
from bandprec_catching.ball import base_time, flight, sample_throws

__all__ = ["CatchTimeNet", "CatchingModel", "TrajectoryNet"]

#: The catch-time offset range: t_catch = t_base + 0.15·tanh(·) (Sec. 5.3).
OFFSET_SCALE = 0.15


class _Standardize(nn.Module):
    """x ↦ (x − mean)/std with fixed statistics ("all values are shifted to lie around 0")."""

    def __init__(self, samples: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("mean", samples.mean(0))
        self.register_buffer("std", samples.std(0).clamp(min=1e-3))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


class CatchTimeNet(nn.Module):
    """Dense 10, 5, 1 units; leaky ReLU, leaky ReLU, tanh (Sec. 5.3): the catch-time offset in [-1, 1]."""

    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(7, 10), nn.LeakyReLU(), nn.Linear(10, 5), nn.LeakyReLU(), nn.Linear(5, 1), nn.Tanh())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)[..., 0]


class TrajectoryNet(nn.Module):
    """Table 1: layers of 20, 100, 101 (residual), 102 (residual), 150 units and D·T outputs.

    The catch time is concatenated to the inputs of layers 2–5, so the residual layers'
    widths (101, 102) equal their inputs' (100 + 1, 101 + 1).
    """

    def __init__(self, knots: int, dof: int) -> None:
        super().__init__()
        self.knots, self.dof = knots, dof
        self.l1 = nn.Linear(6, 20)
        self.l2 = nn.Linear(21, 100)
        self.l3 = nn.Linear(101, 101)
        self.l4 = nn.Linear(102, 102)
        self.l5 = nn.Linear(103, 150)
        self.l6 = nn.Linear(150, knots * dof)
        self.act = nn.LeakyReLU()
        nn.init.zeros_(self.l6.weight)  # the untrained model rests at the start configuration
        nn.init.zeros_(self.l6.bias)

    def forward(self, state: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        t = t[:, None]
        h = self.act(self.l1(state))
        h = self.act(self.l2(torch.cat([h, t], 1)))
        x = torch.cat([h, t], 1)
        h = x + self.act(self.l3(x))
        x = torch.cat([h, t], 1)
        h = x + self.act(self.l4(x))
        h = self.act(self.l5(torch.cat([h, t], 1)))
        return self.l6(h).view(-1, self.knots, self.dof)


class CatchingModel(nn.Module):
    """Fig. 2: (p0, v0) → t_base (eq. 25) → t_catch → (p_catch, v_catch) → q_0 + trajectory.

    ``fixed_catch_time``: t_catch = t_base (ablation); ``learn_start``: q_0 is a parameter
    (the voluntary task input) or a fixed buffer (ablation).
    """

    def __init__(
        self, knots: int, start: torch.Tensor, *, fixed_catch_time: bool = False, learn_start: bool = True
    ) -> None:
        super().__init__()
        self.knots, self.dof = knots, len(start)
        self.fixed_catch_time = fixed_catch_time
        if learn_start:
            self.q0 = nn.Parameter(start.clone())
        else:
            self.register_buffer("q0", start.clone())
        self.catch_time = CatchTimeNet()
        self.trajectory = TrajectoryNet(knots, self.dof)
        gen = torch.Generator().manual_seed(2024)  # fixed input statistics
        throws = sample_throws(4096, gen)
        p0, v0 = throws[:, :3], throws[:, 3:]
        tb, _ = base_time(p0, v0)
        pb, vb = flight(p0, v0, tb)
        self.time_input = _Standardize(torch.cat([pb, vb, tb[:, None]], 1))
        # the trajectory network sees the ball at t_catch, anywhere within the offset range of t_base
        tc = tb + OFFSET_SCALE * (2 * torch.rand(len(tb), generator=gen, dtype=torch.float64) - 1)
        pc, vc = flight(p0, v0, tc)
        self.state_input = _Standardize(torch.cat([pc, vc], 1))
        self.register_buffer("t_mean", tb.mean())
        self.to(torch.float64)

    def timing(self, throws: torch.Tensor) -> dict[str, torch.Tensor]:
        """t_base (eq. 25), t_catch and the ball state then: the ``extras`` of :meth:`forward`
        (``input_z``: the largest |z-score| of the catch-time network's standardised inputs)."""
        p0, v0 = throws[:, :3], throws[:, 3:]
        t_base, ok = base_time(p0, v0)
        pb, vb = flight(p0, v0, t_base)
        inputs = self.time_input(torch.cat([pb, vb, t_base[:, None]], 1))
        t_catch = t_base if self.fixed_catch_time else t_base + OFFSET_SCALE * self.catch_time(inputs)
        p_catch, v_catch = flight(p0, v0, t_catch)
        return {
            "t_catch": t_catch, "t_base": t_base, "p_catch": p_catch, "v_catch": v_catch, "ok": ok,
            "input_z": inputs.detach().abs().amax(dim=1),
        }

    def forward(
        self, throws: torch.Tensor, aim: torch.Tensor | None = None, timing: dict[str, torch.Tensor] | None = None
    ) -> Trajectory:
        """``throws`` ``[B, 6]`` = (p0, v0) at t = 0; ``aim`` ``[B, 3]`` shifts the catch position the
        trajectory network is asked for (the a-posteriori refinement of Sec. 5.5); ``timing``: the
        ``extras`` of an earlier call on the same throws, reused instead of recomputed."""
        x = self.timing(throws) if timing is None else timing
        asked = x["p_catch"] if aim is None else x["p_catch"] + aim
        state = self.state_input(torch.cat([asked, x["v_catch"]], 1))
        q = self.q0 + self.trajectory(state, x["t_catch"] - self.t_mean)
        return Trajectory(q=q, q_start=self.q0.expand(len(throws), self.dof), extras=dict(x))

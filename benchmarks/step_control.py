"""The step control on untuned per-instance problems: plain SGD on the trajectory with the layer's defaults.

    .venv/bin/python benchmarks/step_control.py [--quick] [--out docs/benchmarks.md]

The problem: free trajectory parameters q_1..q_T (no network), the robot starting at rest,
its tool at a target point at mid-trajectory: f(q) = L_τ + L_τ* + 5 L_q̇* (the paper's
weights, Sec. 5.4) + α ‖p_tool(q_{T/2}) − p*‖². Each cell of the envelope (robot × T × α)
is run with ``torch.optim.SGD`` at every learning rate of the sweep for 150 steps through
``bandprec.DynamicsLayer(robot, dt=0.008)`` with nothing else set (the loop passes the layer's own
``memory=layer.new_memory()``, a per-instance loop's state), and through the fixed
damping λ = 0 of the original op for comparison. The loss is not convex: f* is the best local optimum found, by the per-instance solve
(``bandprec.solve``, the target as a ``FramePosition`` term, to a relative decrease of
1e-12) from rest and from the last trajectory of every run. Reported: the peak of f over the run relative to its start (a spike), and the
final f relative to f*; the headline is the worst cell per learning rate.
"""

from __future__ import annotations

import argparse
import math
import platform
import time

import numpy as np
import torch
from _sections import publish

import bandprec

STEPS = 150
LEARNING_RATES = (1e-3, 1e-2, 0.1, 0.3, 1.0)
#: robot → (start configuration, joint offset of the configuration whose tool position is the target, tool frame)
ROBOTS = {
    "ur10": ((0.0, -1.2, 1.6, -1.97, -1.57, 0.0), (0.6, 0.3, -0.4, 0.2, 0.3, 0.0), "tool0"),
    "panda": ((0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785), (0.6, 0.3, -0.4, 0.3, 0.3, -0.2, 0.0), "panda_hand_tcp"),
}
WEIGHTS = {"torque": 1.0, "torque_limit": 1.0, "velocity_limit": 5.0}


class Problem:
    """One cell: a robot, T knots and a target weight α."""

    def __init__(self, robot_name: str, knots: int, alpha: float) -> None:
        self.robot = getattr(bandprec.model.robots, robot_name)()
        start, offset, self.frame = ROBOTS[robot_name]
        self.name, self.knots, self.alpha = robot_name, knots, alpha
        self.kin = bandprec.Kinematics(self.robot)
        self.q0 = torch.tensor(start, dtype=torch.float64)
        self.target = self.kin.position(self.q0 + torch.tensor(offset, dtype=torch.float64), self.frame)
        self.mid = knots // 2  # the target knot

    def initial(self) -> torch.Tensor:
        return self.q0.expand(1, self.knots, self.robot.dof).clone()

    def loss(self, layer: bandprec.DynamicsLayer, q: torch.Tensor, memory: bandprec.StepMemory | None = None) -> torch.Tensor:
        q_out, losses = layer(q, self.q0.expand(1, self.robot.dof), memory=memory)
        task = self.alpha * (self.kin.position(q_out[:, self.mid - 1], self.frame) - self.target).square().sum(-1)
        return (sum(w * losses[k] for k, w in WEIGHTS.items()) + task).sum()

    def value(self, q: torch.Tensor) -> float:
        with torch.no_grad():
            return float(self.loss(bandprec.DynamicsLayer(self.robot, dt=0.008), q))

    def optimum(self, initial: np.ndarray | None = None) -> bandprec.Solution:
        """The per-instance solve from ``initial`` (default: at rest at the start), the target in residual form."""
        terms = bandprec.default_residuals() + [
            bandprec.FramePosition(self.frame, name="target", time="t", target="p", scale=math.sqrt(2.0))
        ]
        data = {"t": np.array([self.mid * 0.008]), "p": self.target[None].numpy()}
        return bandprec.solve(
            self.robot, self.initial().numpy() if initial is None else initial, self.q0[None].numpy(), dt=0.008,
            residuals=terms, constraints=(), weights={"target": self.alpha}, data=data, tolerance=1e-12, max_iterations=1000,
        )

    def sgd(self, lr: float, **layer_options: object) -> tuple[np.ndarray, np.ndarray]:
        """f at every step of plain SGD on q (NaN from a failure on), and the last q."""
        layer = bandprec.DynamicsLayer(self.robot, dt=0.008, **layer_options)
        memory = layer.new_memory()  # the per-instance loop's own state: radii and secant pairs
        q = torch.nn.Parameter(self.initial())
        opt = torch.optim.SGD([q], lr=lr)
        history = np.full(STEPS + 1, np.nan)
        for k in range(STEPS):
            opt.zero_grad()
            try:
                total = self.loss(layer, q, memory)
                history[k] = float(total.detach())
                if not math.isfinite(history[k]):
                    break
                total.backward()
            except (ValueError, ArithmeticError):  # a diverged run: bad input or a failed factorization
                break
            opt.step()
        else:
            history[STEPS] = self.value(q.detach())
        return history, q.detach().numpy()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="one cell per robot (T = 150, α = 10³)")
    parser.add_argument("--out", help="write the tables into this Markdown page (section step-control)")
    args = parser.parse_args()
    cells = [(r, t, a) for r in ROBOTS for t in (75, 150, 225) for a in (1e2, 1e3, 1e4)]
    if args.quick:
        cells = [(r, 150, 1e3) for r in ROBOTS]
    t0 = time.perf_counter()
    # peak, final / f*: the defaults, then λ = 0; then final / the optimum of the run's own basin (defaults)
    rows, worst = [], {lr: [0.0, 0.0, 0.0, 0.0, 0.0] for lr in LEARNING_RATES}
    solves = []
    for name, knots, alpha in cells:
        problem = Problem(name, knots, alpha)
        first = problem.optimum()
        solves.append((name, knots, alpha, float(first.loss[0]), first.seconds, int(first.iterations[0])))
        start = problem.value(problem.initial())
        runs = {lr: (problem.sgd(lr), problem.sgd(lr, trust_region=None)) for lr in LEARNING_RATES}
        # the problem is not convex: f* is the best local optimum found, the solve from rest or from any
        # run's last trajectory (polished by the solve)
        polished = {
            (lr, k): float(problem.optimum(q).loss[0])
            for lr, pair in runs.items() for k, (hist, q) in enumerate(pair) if np.isfinite(hist[-1])
        }
        fstar = min([float(first.loss[0]), *polished.values()])
        line = [f"{name}", f"{knots}", f"{alpha:g}", f"{start:.4g}", f"{fstar:.4g}"]
        for lr in LEARNING_RATES:
            (ours, _), (old, _) = runs[lr]
            peak, final = np.nanmax(ours) / start, ours[-1] / fstar
            old_peak, old_final = np.nanmax(old) / start, old[-1] / fstar
            own = ours[-1] / polished.get((lr, 0), np.nan)  # against the optimum the solve reaches from its last q
            for i, v in enumerate((peak, final, old_peak, old_final, own)):
                worst[lr][i] = max(worst[lr][i], v if np.isfinite(v) else np.inf)
            line.append(f"{peak:.3g} / {final:.4g} / {own:.4g}")
        rows.append("| " + " | ".join(line) + " |")
        print(rows[-1], flush=True)
    elapsed = time.perf_counter() - t0

    def fmt(x: float) -> str:
        return "diverged" if not np.isfinite(x) else f"{x:.4g}"

    lr_head = " | ".join(f"lr {lr:g}" for lr in LEARNING_RATES)
    body = [
        "## The step control on untuned per-instance problems",
        "",
        "Regenerate with",
        "",
        "    .venv/bin/python benchmarks/step_control.py" + (" --quick" if args.quick else "") + " --out docs/benchmarks.md",
        "",
        f"{len(cells)} problems (robot × T × α; the tool to a target at mid-trajectory, the paper's dynamics "
        f"weights), plain SGD on the trajectory for {STEPS} steps through `DynamicsLayer(robot, dt=0.008)` "
        "with nothing else set. f* is the best per-instance optimum found (`bandprec.solve` from rest, and "
        "from the last trajectory of every run). "
        f"{platform.machine()}, {elapsed:.0f} s in all.",
        "",
        "Worst cell per learning rate (peak of f over the run / its start; final f / f*; and, for the defaults, final f "
        "/ the optimum of the run's own basin, the solve started from the run's last trajectory):",
        "",
        f"| step control | {lr_head} |",
        "|---|" + "---|" * len(LEARNING_RATES),
        "| the default trust region | "
        + " | ".join(f"{fmt(worst[lr][0])} / {fmt(worst[lr][1])} / {fmt(worst[lr][4])}" for lr in LEARNING_RATES) + " |",
        "| fixed damping λ = 0 (the original op) | "
        + " | ".join(f"{fmt(worst[lr][2])} / {fmt(worst[lr][3])}" for lr in LEARNING_RATES) + " |",
        "",
        "Every cell with the defaults (peak / final over f* / final over its own basin's optimum):",
        "",
        f"| robot | T | α | f at the start | f* | {lr_head} |",
        "|---|---|---|---|---|" + "---|" * len(LEARNING_RATES),
        *rows,
        "",
        "The per-instance solves from rest (`bandprec.solve`, the target in residual form; f here may lie "
        "above the f* of the table above, where a run found a better local optimum):",
        "",
        "| robot | T | α | f | iterations | seconds |",
        "|---|---|---|---|---|---|",
        *(f"| {n} | {t} | {a:g} | {f:.6g} | {i} | {s:.2f} |" for n, t, a, f, s, i in solves),
    ]
    publish(body, args.out, "step-control")


if __name__ == "__main__":
    main()

"""Speed of the DynamicsLayer against the floor of a bare Python loop of Pinocchio calls.

    .venv/bin/python benchmarks/layer_speed.py [--batch 16] [--knots 225] [--repeats 30]

The floor is the loop of B·(T+1) ``pinocchio.computeRNEADerivatives`` calls from Python
on the layer's own states, with no copies: what any Python-side use of Pinocchio's
analytic derivatives pays at least. All timings are medians of interleaved repeats in
one process, so that the ratios compare like with like on a noisy machine.
"""

from __future__ import annotations

import os

# Idle OpenMP threads (Pinocchio's and PyTorch's) otherwise spin for milliseconds on the
# core that the derivative worker needs; the bandprec command sets the same default.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402
import torch  # noqa: E402

import bandprec  # noqa: E402
from bandprec import ResidualContext, robots  # noqa: E402

HOME = np.array([0.0, -1.57, 1.57, 0.0, 1.57, 0.0])


def sample_trajectories(batch: int, knots: int, dt: float, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Smooth rest-to-rest UR10 motions (a cosine blend to a random goal within ±0.6 rad)."""
    rng = np.random.default_rng(seed)
    goal = HOME + rng.uniform(-0.6, 0.6, (batch, 6))
    s = 0.5 - 0.5 * np.cos(np.pi * np.arange(1, knots + 1) / knots)  # 0 → 1, at rest at both ends
    q = HOME + s[None, :, None] * (goal - HOME)[:, None, :]
    start = np.broadcast_to(HOME, (batch, 6)).copy()
    return torch.from_numpy(q).requires_grad_(), torch.from_numpy(start)


def median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--knots", type=int, default=225)
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()
    dt = 0.008
    robot = robots.ur10()
    q, q_start = sample_trajectories(args.batch, args.knots, dt)

    states = ResidualContext(robot, dt, q.detach().numpy(), q_start[:, None].expand(-1, 2, -1).numpy())._states()
    model, data = robot.model, robot.data
    qs, vs, as_ = states

    def floor() -> None:
        for i in range(qs.shape[0]):
            pin.computeRNEADerivatives(model, data, qs[i], vs[i], as_[i])

    layers = {w: bandprec.DynamicsLayer(robot, dt=dt, workers=w) for w in (0, 1)}
    # the original op's backward, H⁻¹g with no step control, beside the default's trust-region step and its check
    plain = {w: bandprec.DynamicsLayer(robot, dt=dt, workers=w, trust_region=None) for w in (0, 1)}

    def forward(layer):
        def run() -> None:
            with torch.no_grad():
                layer(q, q_start)

        return run

    def forward_backward(layer):
        def run() -> None:
            q_out, losses = layer(q, q_start)
            total = losses["torque"].sum() + losses["torque_limit"].sum() + 5 * losses["velocity_limit"].sum()
            q.grad = None
            (total + 1e-3 * q_out.square().sum()).backward()

        return run

    cases = {"floor": floor}
    for w, layer in layers.items():
        cases[f"forward (workers={w})"] = forward(layer)
        cases[f"forward+backward (workers={w})"] = forward_backward(layer)
    for w, layer in plain.items():
        cases[f"forward+backward, no step control (workers={w})"] = forward_backward(layer)
    for fn in cases.values():  # warm-up: starts the worker process, fills caches
        fn()
    results: dict[str, list[float]] = {k: [] for k in cases}
    rounds = 5
    for _ in range(rounds):  # interleaved, so that drifts in machine load hit all cases alike
        for name, fn in cases.items():
            results[name].append(median_ms(fn, max(1, args.repeats // rounds)))
    med = {k: float(np.median(v)) for k, v in results.items()}
    print(f"UR10, B = {args.batch}, T = {args.knots}: {qs.shape[0]} states; {platform.processor() or platform.machine()}, "
          f"torch {torch.__version__}, pinocchio {pin.__version__}, {torch.get_num_threads()} torch threads, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}")
    print(f"{'case':50s} {'median ms':>10s} {'× floor':>8s}")
    for name, ms in med.items():
        print(f"{name:50s} {ms:10.2f} {ms / med['floor']:8.2f}")
    for layer in [*layers.values(), *plain.values()]:
        layer.close()


if __name__ == "__main__":
    main()

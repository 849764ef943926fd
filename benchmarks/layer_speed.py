"""Speed of the DynamicsLayer against the floor of a bare Python loop of Pinocchio calls.

    .venv/bin/python benchmarks/layer_speed.py [--batch 16] [--knots 225] [--repeats 30] [--phases]

The floor is the loop of B·(T+1) ``pinocchio.computeRNEADerivatives`` calls from Python
on the layer's own states, with no copies: what any Python-side use of Pinocchio's
analytic derivatives pays at least. Every case runs on both paths of :mod:`bandprec.model.dynamics`:
the compiled kernels (the default where built) and the Python reference
(``BANDPREC_KERNELS=python``). All timings are medians of interleaved repeats in one
process, so that the ratios compare like with like on a noisy machine. The script imports
torch before bandprec and sets no OpenMP variable: the settings a user gets.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import time

import numpy as np
import pinocchio as pin
import torch

import bandprec
from bandprec import ResidualContext
from bandprec._native import kernels
from bandprec.layer import backward as backward_module
from bandprec.layer.backward import Backward
from bandprec.linalg import band
from bandprec.model import dynamics, robots

from _timing import interleaved, on_path  # isort: skip (benchmarks/)

#: The original op's ratios to the same floor, as measured on this machine when issue 12 was filed (its
#: TensorFlow build is not part of this repository, so it is not rerun here; it had no step control).
ORIGINAL_OP = {"forward": "≈ 0.25 × (measured earlier)", "forward+backward": "2.1–2.5 × (issue 12)"}
HOME = np.array([0.0, -1.57, 1.57, 0.0, 1.57, 0.0])


def sample_trajectories(batch: int, knots: int, dt: float, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Smooth rest-to-rest UR10 motions (a cosine blend to a random goal within ±0.6 rad)."""
    rng = np.random.default_rng(seed)
    goal = HOME + rng.uniform(-0.6, 0.6, (batch, 6))
    s = 0.5 - 0.5 * np.cos(np.pi * np.arange(1, knots + 1) / knots)  # 0 → 1, at rest at both ends
    q = HOME + s[None, :, None] * (goal - HOME)[:, None, :]
    start = np.broadcast_to(HOME, (batch, 6)).copy()
    return torch.from_numpy(q).requires_grad_(), torch.from_numpy(start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--knots", type=int, default=225)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--phases", action="store_true",
                        help="also print where the default forward + backward spends its time, and its page faults")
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

    paths = ["compiled", "python"] if kernels.available() else ["python"]
    # the default layer (step control on) and the original op's backward, H⁻¹g with no step control
    layers = {
        (path, w, tr): bandprec.DynamicsLayer(robot, dt=dt, workers=w, **({} if tr else {"trust_region": None}))
        for path in paths for w in (0, 1) for tr in (True, False)
    }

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
    for path in paths:
        cases[f"forward, {path}"] = on_path(path, forward(layers[path, 0, True]))
        for w in (0, 1):
            cases[f"forward+backward, {path} (workers={w})"] = on_path(path, forward_backward(layers[path, w, True]))
        for w in (0, 1):
            cases[f"forward+backward, no step control, {path} (workers={w})"] = on_path(
                path, forward_backward(layers[path, w, False])
            )
    med = interleaved(cases, args.repeats)
    print(f"UR10, B = {args.batch}, T = {args.knots}: {qs.shape[0]} states; {platform.processor() or platform.machine()}, "
          f"torch {torch.__version__}, pinocchio {pin.__version__}, {torch.get_num_threads()} torch threads, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}")
    print(f"compiled kernels: {'built' if kernels.available() else kernels.why_unavailable()}; "
          f"{bandprec.model.dynamics.default_threads()} kernel threads (BANDPREC_THREADS={os.environ.get('BANDPREC_THREADS')})")
    print(f"{'case':58s} {'median ms':>10s} {'× floor':>8s}")
    for name, ms in med.items():
        print(f"{name:58s} {ms:10.2f} {ms / med['floor']:8.2f}")
    path = paths[0]  # what a user gets: the compiled kernels where they are built
    ratio = {k: v / med["floor"] for k, v in med.items()}
    print(f"\nissue 12's layer targets, {path} path, default arguments ({'DynamicsLayer(robot, dt)'}: workers=0, step control on):")
    print(f"{'':50s} {'measured':>9s} {'target':>8s}   the original C++/TensorFlow op")
    rows = [
        ("forward", ratio[f"forward, {path}"], "≤ 0.15", ORIGINAL_OP["forward"]),
        ("forward + backward", ratio[f"forward+backward, {path} (workers=0)"], "≤ 0.75", ORIGINAL_OP["forward+backward"]),
        ("forward + backward, no step control (as the op)", ratio[f"forward+backward, no step control, {path} (workers=0)"],
         "", ORIGINAL_OP["forward+backward"]),
    ]
    for label, value, target, op in rows:
        print(f"{label:50s} {value:8.2f}× {target:>8s}   {op}")
    if args.phases:
        phases(on_path(paths[0], forward_backward(layers[paths[0], 0, True])), args.repeats)
    for layer in layers.values():
        layer.close()


#: The parts of a backward that :func:`phases` times: (module, name, label), outermost first.
PHASES = [
    (Backward, "run", "Backward.run (the whole backward)"),
    (Backward, "assemble", "  assemble: linearization, H and g"),
    (dynamics, "torque_jacobian", "    the knot Jacobian of τ (derivative loop)"),
    (band, "gauss_newton", "    H (band assembly)"),
    (band, "gradient", "    g"),
    (Backward, "sane_steps", "  the steps and their check at q − s"),
    (backward_module, "trust_region_steps", "    trust-region steps (factorizations, solves)"),
    (Backward, "residuals", "    residuals at q − s (and the forward's)"),
    (dynamics, "torque", "      τ (rnea)"),
]


def phases(fn, repeats: int) -> None:
    """Wall time and page faults of each part of :data:`PHASES` per call of ``fn``, in one process."""
    totals: dict[str, list[float]] = {label: [0.0, 0.0] for *_, label in PHASES}

    def timed(f, label):
        def wrapper(*a, **k):
            f0, t0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                totals[label][0] += time.perf_counter() - t0
                totals[label][1] += resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0

        return wrapper

    originals = [(owner, name, getattr(owner, name)) for owner, name, _ in PHASES]
    for (owner, name, label), (_, _, f) in zip(PHASES, originals):
        setattr(owner, name, timed(f, label))
    try:
        fn()
        for value in totals.values():
            value[:] = [0.0, 0.0]
        f0, t0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.perf_counter()
        for _ in range(repeats):
            fn()
        wall, faults = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0
    finally:
        for owner, name, f in originals:
            setattr(owner, name, f)
    print(f"\nwhere the default forward + backward spends its time ({os.environ.get('BANDPREC_KERNELS')} path, mean of "
          f"{repeats} calls; BANDPREC_KEEP_MEMORY={os.environ.get('BANDPREC_KEEP_MEMORY')}):")
    print(f"{'part':50s} {'ms':>7s} {'page faults':>12s}")
    print(f"{'forward + backward':50s} {1e3 * wall / repeats:7.2f} {faults / repeats:12.0f}")
    for label, (seconds, count) in totals.items():
        print(f"{label:50s} {1e3 * seconds / repeats:7.2f} {count / repeats:12.0f}")


if __name__ == "__main__":
    main()

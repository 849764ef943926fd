"""Speed of a catching training step against the floor, and of one-ball planning, on both kernel paths.

    .venv/bin/python benchmarks/task_speed.py [MODEL] [--repeats 20] [--balls 300] [--profile]

(a) One training step of the catching task at its defaults, as ``bandprec train catching`` runs it
(``bandprec.training.train._train_step``: the networks, the dynamics layer, the task loss with its kinematics,
the backward and the optimizer step), as a ratio to the floor: the B·(T+1) = 16·226
``pinocchio.computeRNEADerivatives`` calls from Python on that step's states, measured in the same run.
The task loss with its backward alone (on a fixed trajectory) is timed beside it: the part of the step
that the task kinematics (:mod:`bandprec._native.kinematics_kernels`) speed up.
(b) One ball planned with our refinement (``refine(..., "kinematic")`` and the whole ``Catcher.plan``)
with the shipped model (or MODEL, a model file or run directory), median ms per ball.

Both run on the compiled kernels (the default where built) and on the torch/Python reference
(``BANDPREC_KERNELS=python``), as medians of interleaved repeats in one process. torch is imported
before bandprec and no thread or OpenMP variable is set: the settings a user gets. ``--profile``
adds the top of a cProfile of compiled-path training steps.
"""

from __future__ import annotations

import argparse
import collections
import cProfile
import io
import os
import platform
import pstats

import torch

import pinocchio as pin  # isort: skip (after torch: the user's order)
from bandprec import ResidualContext
from bandprec._native import kernels
from bandprec.errors import CheckpointError
from bandprec.tasks import load_task
from bandprec.training.config import build_layer, resolve_config
from bandprec.training.distributed import ranks as current_ranks
from bandprec.training.train import _make_optimizer, _train_step

from _timing import interleaved, on_path  # isort: skip (benchmarks/)


def training_step(repeats: int, profile: bool) -> None:
    config = resolve_config({"task": "catching"})
    task = load_task(config.task, **config.task_options)
    torch.manual_seed(config.seed)
    model = task.build_model()
    optimizer = _make_optimizer(config, task.param_groups(model))
    schedule = task.schedule()
    generator = torch.Generator().manual_seed(config.seed)
    ranks = current_ranks()
    paths = ["compiled", "python"] if kernels.available() else ["python"]
    layers = {}
    for path in paths:  # a helper process reads BANDPREC_KERNELS when it starts: one layer per path
        os.environ["BANDPREC_KERNELS"] = path
        layers[path] = build_layer(task, config)

    # the floor, on the states of one step's trajectory
    with torch.no_grad():
        traj = model(task.sample(config.batch_size, torch.Generator().manual_seed(1)))
    start = traj.q_start if traj.q_start.ndim == 3 else traj.q_start[:, None].expand(-1, 2, -1)
    robot = task.robot
    qs, vs, as_ = ResidualContext(robot, task.dt, traj.q.numpy(), start.numpy())._states()
    pmodel, pdata = robot.model, robot.model.createData()

    def floor() -> None:
        for i in range(qs.shape[0]):
            pin.computeRNEADerivatives(pmodel, pdata, qs[i], vs[i], as_[i])

    def step(path: str):
        def run() -> None:
            _train_step(task, schedule.weights(1), model, layers[path], optimizer, generator, config, 0,
                        collections.deque(maxlen=1), ranks)

        return on_path(path, run)

    inputs = task.sample(config.batch_size, torch.Generator().manual_seed(1))
    weights = schedule.weights(1)
    q_out = traj.q.clone().requires_grad_()

    def task_loss(path: str):
        def run() -> None:  # the task's loss terms on a fixed q_out, forward and backward (no layer, no networks)
            terms = task.loss_terms(inputs, traj, q_out)
            q_out.grad = None
            sum(weights[k] * v.mean() for k, v in terms.items()).backward()

        return on_path(path, run)

    cases = {"floor": floor, **{f"training step, {path}": step(path) for path in paths}}
    cases.update({f"task loss + backward, {path}": task_loss(path) for path in paths})
    med = interleaved(cases, repeats)
    print(f"(a) catching training step: B = {config.batch_size}, T = {traj.q.shape[1]}: {qs.shape[0]} states, "
          f"workers = {config.workers}, trust region and options at the task's defaults")
    print(f"{'case':40s} {'median ms':>10s} {'× floor':>8s}")
    for name, ms in med.items():
        print(f"{name:40s} {ms:10.2f} {ms / med['floor']:8.2f}")
    print(f"issue 12's target: a catching step {med[f'training step, {paths[0]}'] / med['floor']:.2f} × the floor on the "
          f"{paths[0]} path (target ≤ 3 ×; ≈ 7 × when the issue was filed)")
    if profile and "compiled" in paths:
        run = step("compiled")
        profiler = cProfile.Profile()
        profiler.enable()
        for _ in range(repeats):
            run()
        profiler.disable()
        out = io.StringIO()
        pstats.Stats(profiler, stream=out).sort_stats("tottime").print_stats(18)
        print(f"cProfile of {repeats} compiled-path steps (by own time):")
        print("\n".join(line for line in out.getvalue().splitlines()[6:] if line.strip()))
    for layer in layers.values():
        layer.close()


def planning(model_path: str | None, balls: int) -> None:
    from bandprec_catching import Catcher, refine, sample_throws

    try:
        catcher = Catcher.load(model_path)
    except CheckpointError as exc:
        print(f"(b) one-ball planning skipped: {exc}")
        return
    geometry, model = catcher.task.geometry, catcher.model
    throws = sample_throws(1000, torch.Generator().manual_seed(3))
    p0, v0 = throws[:, :3].numpy(), throws[:, 3:].numpy()
    counter = [0]

    def one_refine() -> None:
        i = counter[0] = (counter[0] + 1) % len(throws)
        refine(geometry, model, throws[i : i + 1], "kinematic")

    def one_plan() -> None:
        i = counter[0] = (counter[0] + 1) % len(throws)
        catcher.plan(p0[i : i + 1], v0[i : i + 1], refine="kinematic")

    paths = ["compiled", "python"] if kernels.available() else ["python"]
    cases = {}
    for path in paths:
        cases[f"refine (kinematic), {path}"] = on_path(path, one_refine)
        cases[f"Catcher.plan (kinematic), {path}"] = on_path(path, one_plan)
    med = interleaved(cases, balls)
    print(f"(b) one ball at a time, our refinement, {model_path or 'the shipped model'}:")
    print(f"{'case':40s} {'median ms':>10s}")
    for name, ms in med.items():
        print(f"{name:40s} {ms:10.3f}")
    print(f"issue 12's target: one ball through Catcher.plan with our refinement {med[f'Catcher.plan (kinematic), {paths[0]}']:.3f} "
          "ms (target ≤ 0.5 ms; 1.0–1.1 ms when the issue was filed; the paper ≈ 2 ms)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", nargs="?", help="catching model file or run directory (default: the shipped model)")
    parser.add_argument("--repeats", type=int, default=20, help="training steps per case")
    parser.add_argument("--balls", type=int, default=300, help="planning calls per case")
    parser.add_argument("--profile", action="store_true", help="print a cProfile of compiled-path steps")
    args = parser.parse_args()
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          f"pinocchio {pin.__version__}, {torch.get_num_threads()} torch threads; compiled kernels: "
          f"{'built' if kernels.available() else kernels.why_unavailable()}")
    training_step(args.repeats, args.profile)
    planning(args.model, args.balls)
    os.environ.pop("BANDPREC_KERNELS", None)


if __name__ == "__main__":
    main()

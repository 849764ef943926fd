"""Pictures of a planned catch: the arm at several instants (like the paper's Fig. 4), joint plots, an animation.

The arm is drawn as its kinematic skeleton (the origins of the joints and of ``tool0``
from Pinocchio), the bat as its torus circle; the ball's path comes from the contact
simulation when a :class:`~bandprec_catching.physics.simulation.Recording` is given, else from
the drag-free flight until t_catch and the ball carried at f(q) after it (as the paper's
Fig. 4 does). The green arrow is F/m = f̈ − g, the bat's push on the ball that the balance
term (eqs. 20–23) keeps within θ_max of the bat axis, drawn from the catch on.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin
import torch

from bandprec.tasks import metrics
from bandprec.training.plots import pyplot, save_figure
from bandprec_catching.ball import carried_push, flight
from bandprec_catching.physics.simulation import joint_path
from bandprec_catching.scene import BALL_FRAME, BAT_FRAME, SceneConfig, robot, scene

if TYPE_CHECKING:
    from bandprec_catching.physics.simulation import Recording
    from bandprec_catching.plan.planner import Plan

__all__ = ["animate", "catch_figure", "joint_figure", "save_pictures"]


class _Skeleton:
    """Joint origins, bat circle and ball seat of the scene at configurations q."""

    def __init__(self, scene_config: SceneConfig) -> None:
        self.config = scene_config
        self.model = scene(scene_config)
        self.data = self.model.createData()
        self.tool = self.model.getFrameId("tool0")
        self.bat = self.model.getFrameId(BAT_FRAME)
        self.seat = self.model.getFrameId(BALL_FRAME)

    def __call__(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        pin.framesForwardKinematics(self.model, self.data, q)
        joints = [self.data.oMi[j].translation for j in range(1, self.model.njoints)]
        base = np.array(self.config.base_position)
        points = np.array([base, *joints, self.data.oMf[self.tool].translation])
        bat = self.data.oMf[self.bat]
        phi = np.linspace(0, 2 * math.pi, 40)
        ring = bat.translation + self.config.r_major * (
            np.outer(np.cos(phi), bat.rotation[:, 0]) + np.outer(np.sin(phi), bat.rotation[:, 1])
        )
        return points, ring, self.data.oMf[self.seat].translation.copy(), bat.rotation[:, 2].copy()


def _knot_path(plan: Plan, i: int) -> np.ndarray:
    """Knots 0..T of throw i (knot 0 = the start configuration)."""
    return np.concatenate([plan.q_start[None], plan.q[i]], axis=0)


def _ball_path(plan: Plan, i: int, recording: Recording | None, times: np.ndarray, seats: np.ndarray | None = None) -> np.ndarray:
    """The ball's centre at ``times``: the recording where it has one, else the flight until t_catch and,
    given the seats f(q(times)), the ball carried in the bat after it."""
    free = flight(torch.from_numpy(plan.p0[i])[None], torch.from_numpy(plan.v0[i])[None], torch.from_numpy(times))[0]
    path = free.numpy()
    if recording is not None:
        inside = (times >= recording.time[0]) & (times <= recording.time[-1])
        for axis in range(3):
            path[inside, axis] = np.interp(times[inside], recording.time, recording.ball[:, axis])
        path[times > recording.time[-1]] = recording.ball[-1]
    elif seats is not None:
        after = times >= plan.t_catch[i]
        path[after] = seats[after]
    return path


def _scene_axes(ax, points: np.ndarray, floor: float | None = -0.6) -> tuple[np.ndarray, np.ndarray]:
    """Equal-aspect 3-D axes around ``points`` (z from ``floor`` up at least), with few, small ticks; returns the
    box (low and high corners)."""
    from matplotlib.ticker import MaxNLocator

    lo, hi = points.min(0), points.max(0)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2 + 0.05
    low = np.array([centre[0] - half, centre[1] - half, centre[2] - half if floor is None else max(centre[2] - half, floor)])
    high = centre + half
    ax.set_xlim(low[0], high[0])
    ax.set_ylim(low[1], high[1])
    ax.set_zlim(low[2], high[2])
    ax.set_box_aspect((1, 1, 1))
    for axis, name in zip((ax.xaxis, ax.yaxis, ax.zaxis), "xyz"):
        axis.set_major_locator(MaxNLocator(4))
        axis.set_tick_params(labelsize=7, pad=0)
        axis.set_label_text(f"{name} (m)", fontsize=8)
        axis.labelpad = 2
    ax.view_init(elev=18, azim=-60)
    return low, high


def _inside(path: np.ndarray, box: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """``path`` with its points outside ``box`` left out (NaN): matplotlib's 3-D lines are not clipped to the axes."""
    out = path.astype(float).copy()
    out[((path < box[0] - 1e-9) | (path > box[1] + 1e-9)).any(1)] = np.nan
    return out


def _draw_pedestal(ax, config: SceneConfig) -> None:
    """The mount column under the base (as the collision check assumes it)."""
    x, y, z = config.base_position
    phi = np.linspace(0, 2 * math.pi, 30)
    for h in (z, z - 0.5):
        ax.plot(x + 0.08 * np.cos(phi), y + 0.08 * np.sin(phi), np.full_like(phi, h), color="0.5", lw=0.8)
    for a in (0, math.pi / 2, math.pi, 3 * math.pi / 2):
        ax.plot([x + 0.08 * math.cos(a)] * 2, [y + 0.08 * math.sin(a)] * 2, [z - 0.5, z], color="0.5", lw=0.8)


def _draw_arm(ax, skeleton: _Skeleton, q: np.ndarray, alpha: float, ball: np.ndarray | None, arrow: np.ndarray | None):
    points, ring, seat, _ = skeleton(q)
    ax.plot(*points.T, color="tab:blue", lw=5, alpha=alpha, solid_capstyle="round")
    ax.scatter(*points[1:-1].T, color="navy", s=18, alpha=alpha, depthshade=False)
    ax.plot(*ring.T, color="tab:red", lw=2.5, alpha=alpha)
    if ball is not None:
        ax.scatter(*ball, color="orange", s=90, edgecolor="k", alpha=alpha, depthshade=False)
    if arrow is not None:
        d = 0.15 * arrow / max(np.linalg.norm(arrow), 1e-9)
        ax.quiver(*seat, *d, color="green", lw=2.5, alpha=alpha, arrow_length_ratio=0.3)


def catch_figure(
    plan: Plan, i: int = 0, recording: Recording | None = None, path: str | os.PathLike[str] = "catch.png",
    scene_config: SceneConfig | None = None,
) -> Path:
    """Fig. 4 for one throw: the arm at the start, halfway to the catch, at the catch, halfway to the end
    and at the end, with the ball's path and the bat's push on the ball (green) from the catch on."""
    plt = pyplot()
    skeleton = _Skeleton(scene_config or plan.scene)
    knots = _knot_path(plan, i)
    times = np.arange(len(knots)) * plan.dt
    seats = np.array([skeleton(q)[2] for q in knots])
    ball = _ball_path(plan, i, recording, times, seats)
    reaction = carried_push(seats, plan.dt)
    end = len(knots) - 1
    catch_knot = min(int(math.ceil(plan.t_catch[i] / plan.dt)), end)  # the first knot of eq. 23's sum
    picks = [0, catch_knot // 2, catch_knot, (catch_knot + end) // 2, end]
    near = times >= plan.t_catch[i] - 0.25  # the last 0.25 s of the flight and what follows
    bound = np.vstack([ball[near], *(skeleton(knots[k])[0] for k in picks)])
    fig = plt.figure(figsize=(15, 10))
    for n, k in enumerate(picks):
        ax = fig.add_subplot(2, 3, n + 1, projection="3d")
        _draw_pedestal(ax, skeleton.config)
        box = _scene_axes(ax, bound)
        ax.plot(*_inside(ball, box).T, color="orange", lw=1.2, ls="--")  # the path within the panel's box
        _draw_arm(ax, skeleton, knots[k], 1.0, ball[k] if near[k] else None, reaction[k] if k >= catch_knot else None)
        label = ("start", "approach", "catch", "balancing", "end")[n]
        ax.set_title(f"{label}: t = {k * plan.dt:.2f} s", fontsize=11)
    # the sixth panel: the whole throw, from where it starts, and the arm at the catch
    ax = fig.add_subplot(2, 3, 6, projection="3d")
    _draw_pedestal(ax, skeleton.config)
    _scene_axes(ax, np.vstack([plan.p0[i][None], ball, skeleton(knots[catch_knot])[0]]), floor=None)
    ax.plot(*np.vstack([plan.p0[i][None], ball]).T, color="orange", lw=1.2, ls="--")
    ax.scatter(*plan.p0[i], color="orange", s=40, marker="x", depthshade=False)
    _draw_arm(ax, skeleton, knots[catch_knot], 1.0, ball[catch_knot], None)
    ax.set_title(f"the throw from ({', '.join(f'{c:.2f}' for c in plan.p0[i])}) m, caught at "
                 f"t = {plan.t_catch[i]:.2f} s", fontsize=11)
    fig.suptitle(
        "blue: arm (joint origins), red: bat, orange: ball and its path, green: f̈ − g, the bat's push on the ball "
        "(eqs. 20–23)", fontsize=11,
    )
    return save_figure(fig, path)


def joint_figure(
    plan: Plan, i: int = 0, path: str | os.PathLike[str] = "joints.png", scene_config: SceneConfig | None = None
) -> Path:
    """Joint angles, velocities and torques (eqs. 5–7) over time, the limits dashed, the catch time dotted."""
    from bandprec.residuals import ResidualContext

    plt = pyplot()
    rob = robot(scene_config or plan.scene)
    q = plan.q[i][None]
    start = np.repeat(plan.q_start[None, None], 2, axis=1)
    ctx = ResidualContext(rob, plan.dt, q, start)
    tau, vel = ctx.torque()[0], ctx.velocity()[0]
    t = np.arange(len(tau)) * plan.dt
    knots = _knot_path(plan, i)
    names = [rob.model.names[j] for j in range(1, rob.model.njoints)]
    fig, axes = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, name in enumerate(names):
        c = colors[j % len(colors)]
        axes[0].plot(t, np.degrees(knots[:, j]), color=c, label=name)
        axes[1].plot(t, np.degrees(vel[:, j]), color=c, drawstyle="steps-post")  # constant between knots
        axes[2].plot(t, tau[:, j], color=c)
        for ax, lim in ((axes[1], np.degrees(rob.max_velocity[j])), (axes[2], rob.max_torque[j])):
            ax.axhline(lim, color=c, ls="--", lw=0.7)
            ax.axhline(-lim, color=c, ls="--", lw=0.7)
    for ax, label in zip(axes, ("angle (°)", "velocity (°/s)", "torque (N·m)")):
        ax.axvline(plan.t_catch[i], color="k", ls=":", lw=1)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=3)
    torque, velocity = metrics.limit_ratios(rob, plan.dt, torch.from_numpy(q), torch.from_numpy(plan.q_start[None]))
    axes[0].set_title(
        f"joint trajectory (dashed: limits, dotted: catch at {plan.t_catch[i]:.2f} s); "
        f"peak {100 * torque[0]:.0f} % of τ*, {100 * velocity[0]:.0f} % of q̇*", fontsize=9,
    )
    axes[2].set_xlabel("t (s)")
    return save_figure(fig, path)


def animate(
    plan: Plan, i: int = 0, recording: Recording | None = None, path: str | os.PathLike[str] = "catch.gif",
    scene_config: SceneConfig | None = None, every: int = 4, fps: int = 25,
) -> Path:
    """A GIF of the catch (every ``every``-th knot, then the hold if the recording has one)."""
    plt = pyplot()
    from matplotlib.animation import FuncAnimation, PillowWriter

    skeleton = _Skeleton(scene_config or plan.scene)
    end = plan.q.shape[1]  # T
    t_last = recording.time[-1] if recording is not None else end * plan.dt
    times = np.arange(0.0, t_last + 1e-9, every * plan.dt)
    frames = [skeleton(q) for q in joint_path(plan.q[i], plan.q_start, plan.dt, times)]
    ball = _ball_path(plan, i, recording, times, np.array([f[2] for f in frames]))
    fig = plt.figure(figsize=(6, 5.5))
    ax = fig.add_subplot(projection="3d")
    near = times >= plan.t_catch[i] - 0.2
    bound = np.vstack([ball[near & (times <= plan.t_catch[i] + 0.1)], *(f[0] for f in frames[:: max(1, len(frames) // 8)])])

    def draw(n: int):
        ax.cla()
        _draw_pedestal(ax, skeleton.config)
        box = _scene_axes(ax, bound)
        ax.plot(*_inside(ball[near][: max(0, n + 1 - int(np.argmax(near)))], box).T, color="orange", lw=1, ls="--")
        points, ring, _, _ = frames[n]
        ax.plot(*points.T, color="tab:blue", lw=5, solid_capstyle="round")
        ax.scatter(*points[1:-1].T, color="navy", s=14, depthshade=False)
        ax.plot(*ring.T, color="tab:red", lw=2.5)
        if near[n]:
            ax.scatter(*ball[n], color="orange", s=70, edgecolor="k", depthshade=False)
        ax.set_title(f"t = {times[n]:.2f} s" + ("   (hold)" if times[n] > end * plan.dt else ""), fontsize=9)
        return []

    anim = FuncAnimation(fig, draw, frames=len(frames), blit=False)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    anim.save(path, writer=PillowWriter(fps=fps), dpi=80)
    plt.close(fig)
    return path


def save_pictures(
    plan: Plan, i: int, recording: Recording | None, directory: str | os.PathLike[str],
    scene_config: SceneConfig | None = None,
) -> list[Path]:
    """``catch.png``, ``joints.png`` and ``catch.gif`` of throw i in ``directory``."""
    d = Path(directory)
    return [
        catch_figure(plan, i, recording, d / "catch.png", scene_config),
        joint_figure(plan, i, d / "joints.png", scene_config),
        animate(plan, i, recording, d / "catch.gif", scene_config),
    ]

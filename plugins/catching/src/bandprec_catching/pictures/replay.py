"""Interactive 3-D replays of planned catches: one offline HTML file per throw (``bandprec.viewer``).

The scene: the UR10 on its mount (the pedestal drawn as the box the collision check assumes),
the torus bat on the frame ``bat``, the ball's predicted flight until the catch (orange tube),
the catch point (blue) and the ball's velocity there (arrow), and the ball. Without a contact
simulation the ball flies the drag-free parabola until t_catch and then rides in the bat at
f(q) (as the paper's Fig. 4 does); with one (:func:`~bandprec_catching.physics.simulation.simulate`
with ``record=True``) it follows the simulated path, drawn in the verdict's colour: green
caught, red bounced out or missed. Needs ``pip install 'bandprec[viz]'``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin
import torch

from bandprec import viewer
from bandprec.model.robots import ur10_urdf
from bandprec_catching.ball import carried_push, flight
from bandprec_catching.collisions import MOUNT_SIZE
from bandprec_catching.scene import BALL_FRAME, BAT_FRAME, robot, scene

if TYPE_CHECKING:
    from bandprec_catching.physics.simulation import ContactConfig, Recording, SimulationResult
    from bandprec_catching.plan.planner import Plan

__all__ = [
    "CAUGHT_COLOR", "LOST_COLOR", "PLANNED_COLOR", "PUSH_COLOR", "camera", "push_arrows", "replay_html", "scene_objects",
    "write_replays",
]

PLANNED_COLOR = "#ff8c00"  #: the ball and its predicted flight
CAUGHT_COLOR = "#2ca02c"  #: the simulated ball when it was caught
LOST_COLOR = "#d62728"  #: the simulated ball when it bounced out or was missed
BAT_COLOR = "#c8102e"
PEDESTAL_COLOR = "#8a8d91"
PUSH_COLOR = "#9467bd"  #: the bat's push on the ball after the catch
#: The simulated path is resampled at this spacing (s): fine enough for a 4 ms impact.
SIM_STEP = 0.002


def _check_throw(plan: Plan, i: int) -> None:
    if not 0 <= i < len(plan.q):
        raise ValueError(f"throw index {i} out of range: the plan has {len(plan.q)} throws")


def _served(plan: Plan, i: int) -> bool:
    """Whether the model planned throw i (its q, t_catch and p_catch are the model's), ok or not."""
    served = getattr(plan, "served", None)
    return bool((plan.ok if served is None else served)[i])


def _seats(plan: Plan, i: int) -> np.ndarray:
    """f(q) (the resting ball's centre) at knots 0..T of throw i."""
    model = scene(plan.scene)
    data = model.createData()
    frame = model.getFrameId(BALL_FRAME)
    knots = np.concatenate([plan.q_start[None], plan.q[i]], axis=0)
    out = np.empty((len(knots), 3))
    for k, q in enumerate(knots):
        pin.forwardKinematics(model, data, q)
        out[k] = pin.updateFramePlacement(model, data, frame).translation
    return out


def _flight(plan: Plan, i: int, times: np.ndarray) -> np.ndarray:
    p0, v0 = torch.from_numpy(plan.p0[i])[None], torch.from_numpy(plan.v0[i])[None]
    return flight(p0, v0, torch.from_numpy(np.asarray(times, dtype=np.float64)))[0].numpy()


def _ball_path(
    plan: Plan, i: int, recording: Recording | None, free: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Times and positions of the ball's centre: the flight, then the seat or the simulated path
    (``free``: the flight all the way, as for a ball the simulation never brought near the bat)."""
    T = plan.q.shape[1]
    knot_times = np.arange(T + 1) * plan.dt
    if recording is not None:
        t0, t1 = float(recording.time[0]), float(recording.time[-1])
        before = knot_times[knot_times < t0]
        sim_times = np.arange(t0, t1, SIM_STEP)
        sim_times = np.append(sim_times, t1) if sim_times[-1] < t1 - 1e-9 else sim_times
        sim = np.stack([np.interp(sim_times, recording.time, recording.ball[:, a]) for a in range(3)], axis=1)
        return np.concatenate([before, sim_times]), np.vstack([_flight(plan, i, before), sim])
    if free or not _served(plan, i):
        return knot_times, _flight(plan, i, knot_times)
    t_catch = float(plan.t_catch[i])
    before = knot_times[knot_times < t_catch]
    after = knot_times >= t_catch
    times = np.concatenate([before, [t_catch], knot_times[after]])
    seats = _seats(plan, i)
    points = np.vstack([_flight(plan, i, before), _flight(plan, i, [t_catch]), seats[after]])
    keep = np.concatenate([[True], np.diff(times) > 1e-9])
    return times[keep], points[keep]


#: Knots between the arrows of the bat's push, and their length per m/s² (g: about 10 cm).
PUSH_EVERY, PUSH_SCALE = 10, 0.01


def push_arrows(plan: Plan, i: int = 0) -> list[viewer.SceneObject]:
    """The bat's push on the ball it carries, F/m = f̈ − g (eqs. 20–23), from the catch on: an arrow at the seat f(q)
    every :data:`PUSH_EVERY` knots, each shown until the next one."""
    seats = _seats(plan, i)
    push = carried_push(seats, plan.dt)
    first = min(int(math.ceil(float(plan.t_catch[i]) / plan.dt)), len(seats) - 1)
    return [
        viewer.arrow(f"push_{k}", seats[k], seats[k] + PUSH_SCALE * push[k], PUSH_COLOR, radius=0.003, opacity=0.9,
                     visible=(k * plan.dt, (k + PUSH_EVERY) * plan.dt))
        for k in range(first, len(seats), PUSH_EVERY)
    ]


def scene_objects(
    plan: Plan, i: int = 0, recording: Recording | None = None, verdict: str | None = None
) -> list[viewer.SceneObject]:
    """The catching scene's objects for throw i of ``plan``.

    ``verdict`` (of a simulation) and its ``recording``: the ball follows the simulated path, in the
    verdict's colour; a verdict without a recording (missed far from the bat, not served) flies
    free. Neither: the planned ball, which rides in the bat from t_catch on.
    """
    from bandprec_catching.physics.simulation import CAUGHT

    _check_throw(plan, i)
    config = plan.scene
    base = np.asarray(config.base_position, dtype=np.float64)
    objects = [
        viewer.box("pedestal", MOUNT_SIZE, PEDESTAL_COLOR, centre=base - np.array([0.0, 0.0, MOUNT_SIZE[2] / 2 + 1e-3])),
        viewer.torus("bat", config.r_major, config.r_minor, BAT_COLOR, frame=BAT_FRAME),
    ]
    T = plan.q.shape[1]
    t_end = float(plan.t_catch[i]) if _served(plan, i) else T * plan.dt
    predicted = _flight(plan, i, np.linspace(0.0, t_end, max(2, int(math.ceil(t_end / 0.01)) + 1)))
    objects.append(viewer.polyline("predicted_flight", predicted, PLANNED_COLOR, radius=0.004, opacity=0.6))
    if _served(plan, i):
        p, v = plan.p_catch[i], plan.v_catch[i]
        objects.append(viewer.marker("catch_point", p, "#1f77b4", radius=0.012, opacity=0.8))
        objects.append(viewer.arrow("catch_velocity", p - 0.05 * v, p, "#1f77b4", radius=0.004, opacity=0.8))
        objects += push_arrows(plan, i)
    times, path = _ball_path(plan, i, recording, free=verdict is not None)
    color = PLANNED_COLOR if verdict is None else CAUGHT_COLOR if verdict == CAUGHT else LOST_COLOR
    if recording is not None:
        objects.append(viewer.polyline("simulated_path", path[times >= recording.time[0]], color, radius=0.0025,
                                       opacity=0.8))
    objects.append(viewer.sphere("ball", config.r_ball, color, path=path, times=times))
    return objects


def camera(plan: Plan, i: int = 0) -> viewer.Camera:
    """A view from the side (−y), the robot on the left, the ball coming in from the right."""
    base = np.asarray(plan.scene.base_position, dtype=np.float64)
    catch = plan.p_catch[i] if _served(plan, i) else base + np.array([0.8, 0.0, 0.1])
    target = np.array([(base[0] + catch[0]) / 2 + 0.25, (base[1] + catch[1]) / 2, catch[2] - 0.05])
    position = target + np.array([0.6, -2.3, 0.6])
    return viewer.Camera(tuple(position.round(4).tolist()), tuple(target.round(4).tolist()), fov=40.0)


def replay_html(
    plan: Plan, path: str | os.PathLike[str], i: int = 0, result: SimulationResult | None = None, *,
    contact: ContactConfig | None = None, title: str | None = None, **options,
) -> viewer.Replay:
    """Write the replay of throw i of ``plan`` to ``path`` (one HTML file).

    ``result``: a :func:`~bandprec_catching.physics.simulation.simulate` result of the same plan made with
    ``record=True`` (its ball is shown, coloured by verdict). ``contact`` only labels the title.
    ``options`` go to :func:`bandprec.viewer.replay_html` (e.g. ``camera``, ``compress``).
    """
    out = viewer.check_output_path(path)
    viewer.require_meshcat()  # a clear ImportError before any work
    _check_throw(plan, i)
    recording, verdict = None, None
    if result is not None:
        if len(result.verdict) != len(plan.q):
            raise ValueError(f"the simulation result has {len(result.verdict)} throws, the plan {len(plan.q)}")
        verdict = str(result.verdict[i])
        if result.recordings:
            recording = result.recordings[i]
        elif verdict != "not served":
            raise ValueError("the simulation result holds no recordings: simulate(plan, ..., record=True)")
    if title is None:
        title = _title(plan, i, verdict, contact)
    options.setdefault("camera", camera(plan, i))
    options.setdefault("floor", plan.scene.base_position[2] - MOUNT_SIZE[2])
    return viewer.replay_html(
        robot(plan.scene), plan.q[i], plan.dt, out, start=plan.q_start, extras=scene_objects(plan, i, recording, verdict),
        urdf=ur10_urdf(), title=title, **options,
    )


def _title(plan: Plan, i: int, verdict: str | None, contact: ContactConfig | None) -> str:
    reason = getattr(plan, "reason", None)
    if not _served(plan, i):
        head = "not served" + (f" ({reason[i]})" if reason is not None and reason[i] else "")
    else:
        head = f"catch at {plan.t_catch[i]:.3f} s"
        if not plan.ok[i]:
            head += " (not expected to catch" + (f": {reason[i]})" if reason is not None and reason[i] else ")")
    if verdict is not None:
        head += f", simulated: {verdict}"
        if contact is not None:
            head += f" (restitution {contact.restitution:g}, friction {contact.friction:g})"
    return head


def write_replays(
    plan: Plan, result: SimulationResult, directory: str | os.PathLike[str], contact: ContactConfig | None = None, *,
    per_verdict: int = 1, throws: Sequence[int] | None = None, **options,
) -> list[Path]:
    """Replays of some simulated throws in ``directory`` (``throw_0007_caught.html``, …): by default the first
    ``per_verdict`` throws of each verdict. The chosen throws are simulated again with ``record=True``."""
    from bandprec_catching.physics.simulation import ContactConfig, simulate, subset

    d = Path(directory)
    if d.exists() and not d.is_dir():
        raise ValueError(f"cannot write replays to {d}: it is not a directory")
    viewer.require_meshcat()
    if throws is None:
        throws = []
        for v in dict.fromkeys(result.verdict.tolist()):
            if v != "not served":
                throws += np.flatnonzero(result.verdict == v)[:per_verdict].tolist()
    throws = sorted(int(k) for k in throws)
    if not throws:
        return []
    d.mkdir(parents=True, exist_ok=True)
    contact = contact or ContactConfig()
    chosen = subset(plan, np.array(throws))
    again = simulate(chosen, contact, record=True)
    paths = []
    for k, index in enumerate(throws):
        name = f"throw_{index:04d}_{str(again.verdict[k]).replace(' ', '_')}.html"
        title = f"throw {index}: " + _title(chosen, k, str(again.verdict[k]), contact)
        paths.append(replay_html(chosen, d / name, k, again, contact=contact, title=title, **options).path)
    return paths

"""MuJoCo against Drake (hydroelastic) on the same planned throws: success rates and the per-throw disagreement.

    .venv/bin/python benchmarks/engine_comparison.py --throws 100 --seed 0 --workers 2 --out comparison.jsonl
    .venv/bin/python benchmarks/engine_comparison.py --off-axis     # a 4 m/s drop a few mm off the axis, both engines
    .venv/bin/python benchmarks/engine_comparison.py --off-axis --friction 0 --engines mujoco   # ... with other settings

The shipped model plans ``--throws`` random throws (``sample_throws``, ``torch.Generator().manual_seed(seed)``);
each is simulated by ``simulation.simulate(plan_i, engine=...)`` with the default ``ContactConfig()``
and recorded. One JSON line per throw and engine goes to ``--out`` as it finishes (Drake takes about
half a minute per throw); the summary is printed at the end.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import time
from pathlib import Path

import numpy as np
import torch
from bandprec_catching import sample_throws
from bandprec_catching.physics import simulation as sim_
from bandprec_catching.plan.planner import Catcher, Plan
from bandprec_catching.scene import SceneConfig

__all__ = ["features", "main", "off_axis"]


def features(result: sim_.SimulationResult, scene_config: SceneConfig, timestep: float) -> dict:
    """One throw's verdict and what its recording says about the first impact."""
    rec = result.recordings[0]
    out = {
        "verdict": str(result.verdict[0]),
        "first_contact": float(result.first_contact[0]),
        "impact_speed": float(result.impact_speed[0]),
        "impact_normal_speed": float(result.impact_normal_speed[0]),
        "contact_offset": float(result.contact_offset[0]),
        "final_offset": float(result.final_offset[0]),
    }
    if rec is None or not rec.contact.any():
        return out
    c = rec.contact
    k0 = int(np.argmax(c))
    k1 = k0 + int(np.argmin(c[k0:])) if not c[k0:].all() else len(c)  # the first impact ends here
    seat = rec.bat_position + rec.bat_rotation[:, :, 2] * scene_config.ball_height
    rel = np.diff(rec.ball - seat, axis=0) / timestep  # the ball's velocity relative to the (moving) seat
    out.update(
        first_impact_duration=(k1 - k0) * timestep,
        contact_episodes=int(c[0]) + int(np.sum(c[1:] & ~c[:-1])),
        contact_fraction=float(c[k0:].mean()),
        rebound_speed=float(np.linalg.norm(rel[k1])) if k1 < len(rel) else 0.0,
        max_seat_distance=float(np.linalg.norm(rec.ball[k0:] - seat[k0:], axis=1).max()),
    )
    return out


def _job(args: tuple[Plan, int, str]) -> dict:
    plan, i, engine = args
    start = time.perf_counter()
    result = sim_.simulate(sim_.subset(plan, np.array([i])), engine=engine, record=True)
    row = features(result, plan.scene, sim_.ContactConfig().timestep)
    return {"throw": i, "engine": engine, "seconds": time.perf_counter() - start, **row}


def off_axis(
    contact: sim_.ContactConfig | None = None, engines: tuple[str, ...] = sim_.ENGINES, speed: float = 4.0,
    offsets: tuple[float, ...] = (0.0, 0.002, 0.004, 0.006, 0.01),
) -> None:
    """A ball falling at ``speed`` onto a static, level bat, its centre ``offsets`` m off the axis: each engine's
    verdict, the first impact's duration, the rebound height above the seat and the sideways excursion."""
    scene, c = SceneConfig(), contact or sim_.ContactConfig()
    sims = {name: sim_.make_simulator(name, scene, c) for name in engines}
    times = c.timestep * np.arange(int(round(0.3 / c.timestep)) + 1)
    pos, rot = np.repeat(np.array([[1.0, 0.3, 0.0]]), len(times), axis=0), np.repeat(np.eye(3)[None], len(times), axis=0)
    seat = pos[0] + [0.0, 0.0, scene.ball_height]
    for off in offsets:
        row = []
        for name, sim in sims.items():
            out = sim.drive(times, pos, rot, seat + [off, 0.0, 0.005], np.array([0.0, 0.0, -speed]), 0.1, seat, record=True)
            rec, contact = out.recording, out.recording.contact
            k0 = int(np.argmax(contact))
            k1 = len(contact) if contact[k0:].all() else k0 + int(np.argmin(contact[k0:]))
            first = "stays in contact" if k1 == len(contact) else f"first impact {1e3 * (k1 - k0) * c.timestep:.2f} ms"
            rebound = 1e3 * (rec.ball[k1:, 2].max() - seat[2]) if k1 < len(contact) else 0.0
            sideways = 1e3 * np.abs(rec.ball[:, 0] - seat[0]).max()
            row.append(f"{name} {out.verdict}, {first}, rebound {rebound:.1f} mm, sideways {sideways:.1f} mm")
        print(f"{1e3 * off:4.0f} mm off: " + " | ".join(row), flush=True)


def main(argv: list[str] | None = None) -> None:
    """Run both engines on the throws and print the comparison."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--throws", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("engine_comparison.jsonl"))
    parser.add_argument("--off-axis", action="store_true", help="only the off-axis drop (off_axis)")
    parser.add_argument("--restitution", type=float, default=sim_.ContactConfig().restitution, help="with --off-axis")
    parser.add_argument("--friction", type=float, default=sim_.ContactConfig().friction, help="with --off-axis")
    parser.add_argument("--engines", default=",".join(sim_.ENGINES), help="with --off-axis: comma-separated")
    args = parser.parse_args(argv)
    if args.off_axis:
        contact = sim_.ContactConfig(restitution=args.restitution, friction=args.friction)
        off_axis(contact, tuple(args.engines.split(",")))
        return
    throws = sample_throws(args.throws, torch.Generator().manual_seed(args.seed)).numpy()
    plan = Catcher.load(None).plan(throws[:, :3], throws[:, 3:])
    rows: dict[str, dict[int, dict]] = {"mujoco": {}, "drake": {}}
    with args.out.open("w") as f:
        for i in range(args.throws):
            row = _job((plan, i, "mujoco"))
            rows["mujoco"][i] = row
            f.write(json.dumps(row) + "\n")
        f.flush()
        with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
            for row in pool.imap_unordered(_job, [(plan, i, "drake") for i in range(args.throws)]):
                rows["drake"][row["throw"]] = row
                f.write(json.dumps(row) + "\n")
                f.flush()
    summarize(rows)


def summarize(rows: dict[str, dict[int, dict]]) -> None:
    """Success rates, the disagreements and the mean impact figures of both engines."""
    both = sorted(set(rows["mujoco"]) & set(rows["drake"]))
    for engine in ("mujoco", "drake"):
        verdicts = [rows[engine][i]["verdict"] for i in both]
        counts = {v: verdicts.count(v) for v in sorted(set(verdicts))}
        print(f"{engine:7s} caught {counts.get(sim_.CAUGHT, 0)}/{len(both)}  {counts}")
        for key in ("impact_speed", "impact_normal_speed", "first_impact_duration", "rebound_speed", "max_seat_distance"):
            values = [rows[engine][i].get(key, np.nan) for i in both]
            print(f"    {key:22s} mean {np.nanmean(values):.4f}  min {np.nanmin(values):.4f}  max {np.nanmax(values):.4f}")
    differ = [i for i in both if rows["mujoco"][i]["verdict"] != rows["drake"][i]["verdict"]]
    print(f"disagree on {len(differ)} of {len(both)}: {differ}")
    for i in differ:
        m, d = rows["mujoco"][i], rows["drake"][i]
        print(f"  throw {i}: mujoco {m['verdict']}, drake {d['verdict']}; impact {m['impact_speed']:.2f}/{d['impact_speed']:.2f} m/s, "
              f"rebound {m.get('rebound_speed', 0):.2f}/{d.get('rebound_speed', 0):.2f} m/s, "
              f"first impact {1e3 * m.get('first_impact_duration', 0):.2f}/{1e3 * d.get('first_impact_duration', 0):.2f} ms, "
              f"off axis {1e3 * m['contact_offset']:.3f}/{1e3 * d['contact_offset']:.3f} mm")


if __name__ == "__main__":
    main()

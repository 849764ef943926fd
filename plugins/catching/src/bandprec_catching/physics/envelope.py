"""Catch success over a declared envelope of contact models: the worst cell is the headline figure.

A plan that holds only where friction happens to lock the ball is not a catch. The default
envelope (:func:`default_envelope`, docs/simulation.md) crosses MuJoCo's two friction cones with
three restitutions and three friction coefficients (18 cells at the plan's ball and timing), and
adds, for each cone at the default contact, a smaller and a larger ball than the plan was made
for and a bat that runs its plan 5 ms early or late (8 cells): 26 cells. :func:`simulate_envelope`
runs all cells of a plan in one process pool; :class:`EnvelopeResult` holds every cell's
:class:`~bandprec_catching.physics.driver.SimulationResult` and names the worst.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bandprec_catching.physics.contact import CONES, ContactConfig
from bandprec_catching.physics.simulation import CAUGHT, Progress, SimulationResult, simulate_settings
from bandprec_catching.plan.planner import Plan
from bandprec_catching.scene import SceneConfig

__all__ = [
    "BALL_RADII",
    "BAT_DELAYS",
    "Cell",
    "EnvelopeResult",
    "FRICTIONS",
    "RESTITUTIONS",
    "default_envelope",
    "simulate_envelope",
]

RESTITUTIONS = (0.2, 0.3, 0.5)
FRICTIONS = (0.3, 0.5, 0.8)
BALL_RADII = (0.0375, 0.0425)  #: m, for plans made for 40 mm
BAT_DELAYS = (-0.005, 0.005)  #: s, the bat early / late


@dataclass(frozen=True)
class Cell:
    """One contact setting: MuJoCo's friction cone, restitution, friction, the simulated ball's radius
    (None: the plan's) and the bat's timing error (s late)."""

    cone: str = "elliptic"
    restitution: float = 0.3
    friction: float = 0.5
    r_ball: float | None = None
    bat_delay: float = 0.0

    def contact(self, base: ContactConfig = ContactConfig()) -> ContactConfig:
        """``base`` with this cell's cone, restitution, friction and timing error."""
        return dataclasses.replace(
            base, cone=self.cone, restitution=self.restitution, friction=self.friction, bat_delay=self.bat_delay
        )

    def scene(self, plan_scene: SceneConfig) -> SceneConfig:
        """The simulated scene: the plan's, with this cell's ball."""
        return plan_scene if self.r_ball is None else dataclasses.replace(plan_scene, r_ball=self.r_ball)

    @property
    def label(self) -> str:
        """E.g. ``pyramidal e 0.3 μ 0.5`` (+ ``ball 42.5 mm``, ``bat +5 ms``)."""
        text = f"{self.cone} e {self.restitution:g} μ {self.friction:g}"
        if self.r_ball is not None:
            text += f" ball {1e3 * self.r_ball:g} mm"
        if self.bat_delay:
            text += f" bat {1e3 * self.bat_delay:+g} ms"
        return text


def default_envelope() -> list[Cell]:
    """The declared envelope (module docstring): 18 contact cells and 8 ball-size and timing cells."""
    cells = [Cell(cone, e, mu) for cone in CONES for e in RESTITUTIONS for mu in FRICTIONS]
    base = ContactConfig()
    for cone in CONES:
        cells += [Cell(cone, base.restitution, base.friction, r_ball=r) for r in BALL_RADII]
        cells += [Cell(cone, base.restitution, base.friction, bat_delay=d) for d in BAT_DELAYS]
    return cells


@dataclass
class EnvelopeResult:
    """Every cell's simulation of the same plan."""

    cells: list[Cell]
    results: list[SimulationResult]

    @property
    def rates(self) -> np.ndarray:
        """``[cells]`` caught / served."""
        return np.array([r.success_rate for r in self.results])

    @property
    def worst(self) -> tuple[Cell, float]:
        """The cell with the lowest success rate (the first of equals) and its rate."""
        k = int(np.argmin(self.rates))
        return self.cells[k], float(self.rates[k])

    def caught_everywhere(self) -> np.ndarray:
        """``[throws]`` bool: caught in every cell."""
        return np.all([r.verdict == CAUGHT for r in self.results], axis=0)

    def table(self) -> str:
        """A Markdown table: one row per cell, the worst marked."""
        worst = int(np.argmin(self.rates))
        lines = ["| cell | caught | bounced out | missed | served |", "|---|---|---|---|---|"]
        for k, (cell, result) in enumerate(zip(self.cells, self.results)):
            c = result.counts()
            rate = f"{100 * result.success_rate:.1f} %"
            lines.append(
                f"| {cell.label}{' (worst)' if k == worst else ''} | {f'**{rate}**' if k == worst else rate} | "
                f"{c['bounced out']} | {c['missed']} | {result.served} |"
            )
        return "\n".join(lines)

    def summary(self) -> dict:
        """JSON-ready figures: per cell and the worst."""
        cell, rate = self.worst
        return {
            "worst_cell": cell.label, "worst_success_rate": rate,
            "cells": [{**dataclasses.asdict(c), "label": c.label, "success_rate": r.success_rate, **r.counts()}
                      for c, r in zip(self.cells, self.results)],
        }


def simulate_envelope(
    plan: Plan,
    cells: Sequence[Cell] | None = None,
    *,
    base: ContactConfig = ContactConfig(),
    engine: str = "mujoco",
    workers: int = 0,
    progress: Progress | None = None,
) -> EnvelopeResult:
    """Simulate ``plan`` in every cell (default: :func:`default_envelope`), ``base`` supplying the other
    contact settings; ``workers`` processes share all cells' throws."""
    cells = list(default_envelope() if cells is None else cells)
    if not cells:
        raise ValueError("the envelope needs at least one cell")
    settings = [(cell.contact(base), cell.scene(plan.scene)) for cell in cells]
    return EnvelopeResult(cells, simulate_settings(plan, settings, workers=workers, engine=engine, progress=progress))

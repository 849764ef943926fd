"""Pictures of plans: 3-D replays (:mod:`~bandprec_catching.pictures.replay`, meshcat) and figures
(:mod:`~bandprec_catching.pictures.figures`, matplotlib), whose names this package re-exports as the 0.1
module ``bandprec_catching.pictures`` had them."""

from __future__ import annotations

from bandprec_catching.pictures.figures import animate, catch_figure, joint_figure, save_pictures

__all__ = ["animate", "catch_figure", "joint_figure", "save_pictures"]

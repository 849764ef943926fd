"""The autograd layer (Fig. 2): forward losses and a copy of q, backward the preconditioned step.

:mod:`~bandprec.layer.dynamics_layer` is the ``nn.Module``, :mod:`~bandprec.layer.backward` everything its backward
computes, :mod:`~bandprec.layer.step_memory` the per-sample trust radii and secant pairs, :mod:`~bandprec.layer.workers`
the helper processes that take shares of a batch.
"""

from __future__ import annotations

from bandprec.layer.backward import StartGradient
from bandprec.layer.dynamics_layer import DynamicsLayer
from bandprec.layer.step_memory import StepMemory

__all__ = ["DynamicsLayer", "StartGradient", "StepMemory"]

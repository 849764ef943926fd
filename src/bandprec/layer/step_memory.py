"""What a per-instance loop learns about its samples across backward calls: trust radii and the task's curvature.

A :class:`StepMemory` is the caller's: the layer keeps nothing across calls, and reads and updates the memory
passed to it (``layer(q, q_start, memory=m)``, ``m = layer.new_memory()``), the way an optimizer's state is
passed. Without one every backward starts from the initial radius and H alone. :func:`next_radius` is the
one radius rule, which :func:`bandprec.solve` follows too.

H (eq. 14) holds the curvature of the dynamic loss only. When the layer sees a sample again
after the optimizer moved that sample's trajectory along the very step the layer returned
(q_new = q_old − c·s_old, c > 0: plain gradient descent on the trajectory itself, a
per-instance problem), it knows the step taken and can measure two things:

* the task curvature along it: the change y = g_task,new − g_task,old of the task gradient
  over the step d = q_new − q_old. The last few pairs (d, y) give the low-rank secant model
  B = Y (sym SᵀY)⁺ Yᵀ of the task Hessian (B d_i = y_i for exactly quadratic tasks), which
  the next step adds to H (a structured quasi-Newton step: H exact, the task part learned);
* the ratio ρ of actual to predicted decrease of the loss, the classical trust-region test:
  the actual change is the exact change of the weighted dynamic loss plus the task part
  ½(g_task,old + g_task,new)ᵀd (the trapezoid rule, exact for quadratics); the predicted one
  is the step's own model −c gᵀs + ½c² sᵀ(H + B)s. ρ < ¼ shrinks the sample's radius to a
  quarter of its last step; ρ > ¾ doubles it where the region bounded that step (up to ten
  times the initial radius).

In training a network no sample's trajectory moves along its own step (the samples change,
and a weight update mixes them), so nothing would be learned there: the trainer passes a fresh memory per
step only to read the steps back (:attr:`StepMemory.last_steps`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bandprec.linalg.trust_region import Steps

__all__ = ["StepMemory", "low_rank_curvature", "next_radius"]

#: Relative tolerance of "the trajectory moved along the step returned for it".
ALONG = 1e-6


def next_radius(
    radius: np.ndarray, rho: np.ndarray, step_norm: np.ndarray, bounded: np.ndarray, *, floor: float, ceiling: float
) -> np.ndarray:
    """The classical trust-region update of the radii ``[B]`` after steps of norm ``step_norm`` whose actual
    decrease was ``rho`` times the predicted one: ρ < ¼ gives a quarter of the step (at least ``floor``),
    ρ > ¾ on a ``bounded`` step doubles the radius (at most ``ceiling``), else it stays."""
    shrink = np.maximum(0.25 * step_norm, floor)
    grow = np.minimum(2.0 * radius, ceiling)
    return np.where(rho < 0.25, shrink, np.where((rho > 0.75) & bounded, grow, radius))


@dataclass
class _Sample:
    pairs: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    radius: float = 0.0
    taken: bool = False  #: the optimizer moved this sample along its step at least once


class StepMemory:
    """Per-sample trust radii and secant pairs of one layer (module docstring).

    ``memory``: the number of secant pairs kept per sample (0: no task curvature is learned);
    ``adaptive``: whether radii and pairs are learned at all; a radius grows to at most
    ``max_growth`` times the initial one.
    """

    def __init__(self, *, memory: int = 6, adaptive: bool = True, max_growth: float = 10.0) -> None:
        self.memory = int(memory)
        self.adaptive = bool(adaptive)
        self.max_growth = float(max_growth)
        self.radius = 0.0
        self._last: dict[str, np.ndarray] | None = None
        self._now: dict[str, np.ndarray] = {}
        self._samples: list[_Sample] = []
        #: The trust-region steps of the last backward that used this memory (λ_b, whether the region bounded
        #: them), or None.
        self.last_steps: Steps | None = None

    def reset(self) -> None:
        """Forget every sample."""
        self._last, self._samples = None, []

    def plan(
        self, q: np.ndarray, task: np.ndarray, dyn_loss: np.ndarray, weights: np.ndarray, radius: float
    ) -> tuple[np.ndarray, list[np.ndarray | None], np.ndarray]:
        """The radius ``[B]``, the low-rank task curvature U_b (or None) and whether the optimizer is
        known to take the sample's steps as they are (``[B]`` bool), for this batch's steps.

        ``q``, ``task`` ``[B, N]``: the free knots and the task gradient; ``dyn_loss`` ``[B]``:
        the weighted dynamic loss; ``weights`` ``[B, K]``: the weights of the dynamics terms;
        ``radius``: the initial radius (of the whole step's norm), for samples seen first.
        """
        bsz = q.shape[0]
        last = self._last
        same = (
            self.adaptive
            and last is not None
            and last["q"].shape == q.shape
            and radius == self.radius
            and np.array_equal(last["weights"], weights)
        )
        self.radius, self.max_radius = float(radius), float(radius) * self.max_growth
        if not same:
            self._samples = [_Sample(radius=self.radius) for _ in range(bsz)]
        else:
            for b in range(bsz):
                self._update(b, q[b], task[b], float(dyn_loss[b]))
        self._now = {"q": q.copy(), "task": task.copy(), "dyn": np.array(dyn_loss, dtype=np.float64), "weights": weights.copy()}
        radius = np.array([s.radius for s in self._samples])
        taken = np.array([s.taken for s in self._samples], dtype=bool)
        return radius, [low_rank_curvature(s.pairs) for s in self._samples], taken

    def record(self, steps: Steps, gradient_dot_step: np.ndarray, radius: np.ndarray) -> None:
        """Keep this batch's steps (call after :meth:`plan`, with the steps it led to and the radii
        they were finally solved with, which the layer may have lowered)."""
        self.last_steps = steps
        self._last = {**self._now, "s": steps.steps.copy(), "gs": np.asarray(gradient_dot_step, dtype=np.float64),
                      "curv": steps.curvature.copy()}
        for sample, r in zip(self._samples, radius):
            sample.radius = min(sample.radius, float(r))

    def _update(self, b: int, q: np.ndarray, task: np.ndarray, dyn: float) -> None:
        last, sample = self._last, self._samples[b]
        s, d = last["s"][b], q - last["q"][b]
        ss, nd = float(s @ s), float(np.linalg.norm(d))
        c = -float(d @ s) / ss if ss > 0 else 0.0
        slack = ALONG * nd + 1e-13 * float(np.linalg.norm(q))
        if not (c > 0 and nd > 0 and np.linalg.norm(d + c * s) <= slack):  # not a step along s: a new sample
            self._samples[b] = _Sample(radius=self.radius)
            return
        sample.taken = True
        y = task - last["task"][b]
        actual = dyn - last["dyn"][b] + 0.5 * float((last["task"][b] + task) @ d)
        predicted = -c * last["gs"][b] + 0.5 * c * c * last["curv"][b]
        rho = actual / predicted if predicted < 0 else -1.0
        norm_s = float(np.sqrt(ss))
        if abs(predicted) > 1e-12 * max(abs(dyn), 1e-300):  # else converged: ρ would be rounding noise
            bounded = norm_s >= 0.8 * sample.radius  # the region bounded the step
            sample.radius = float(next_radius(
                np.float64(sample.radius), np.float64(rho), np.float64(norm_s), np.bool_(bounded),
                floor=1e-12 * self.radius, ceiling=self.max_radius,
            ))
        if self.memory and float(d @ y) > 1e-12 * nd * float(np.linalg.norm(y)):
            sample.pairs = (sample.pairs + [(d, y)])[-self.memory :]


def low_rank_curvature(pairs: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray | None:
    """U with UUᵀ = Y (sym SᵀY)⁺ Yᵀ over secant pairs (d_i, y_i) (its positive part), or None.

    For a quadratic task loss with Hessian A (y_i = A d_i) this is A on the span of the steps:
    B d_i = y_i.
    """
    if not pairs:
        return None
    s = np.stack([p[0] for p in pairs], axis=1)
    y = np.stack([p[1] for p in pairs], axis=1)
    m = s.T @ y
    mu, v = np.linalg.eigh(0.5 * (m + m.T))
    keep = mu > 1e-10 * max(float(mu.max()), 0.0)
    if not keep.any():
        return None
    return y @ (v[:, keep] / np.sqrt(mu[keep]))

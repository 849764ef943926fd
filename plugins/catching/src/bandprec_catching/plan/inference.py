"""The catching model's forward in NumPy, for planning: the arithmetic of :class:`~bandprec_catching.plan.networks.CatchingModel`
on a snapshot of its weights (Sec. 5.3, eq. 25).

One throw through the two networks is some fifty small torch calls, whose overhead is most of a
planning call; the same arithmetic in NumPy costs a fraction of it (docs/benchmarks.md: ``Catcher.plan``
1.07 ms before, 0.43 ms with it). :meth:`FrozenModel.of` keeps one snapshot per model and takes a new
one when the model has changed since: a tensor replaced or written in place (its ``_version`` counter:
optimizer steps, ``load_state_dict``), a submodule replaced, ``fixed_catch_time`` or an activation's
slope changed. A write through ``tensor.data`` bumps no version: call :meth:`FrozenModel.forget`
after one. The tests hold the snapshot to the torch model to 1e-12.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from torch import nn

from bandprec_catching.ball import GRAVITY
from bandprec_catching.plan.networks import OFFSET_SCALE, CatchingModel

__all__ = ["FrozenModel"]

_G = np.array(GRAVITY)


def _flight(p0: np.ndarray, v0: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`bandprec_catching.ball.flight` in NumPy."""
    t = t[..., None]
    return p0 + v0 * t + 0.5 * _G * t**2, v0 + _G * t


def _base_time(p0: np.ndarray, v0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`bandprec_catching.ball.base_time` in NumPy (eq. 25)."""
    gz = GRAVITY[2]
    disc = v0[:, 2] ** 2 - 2.0 * p0[:, 2] * gz
    t = -(v0[:, 2] + np.sqrt(np.maximum(disc, 0.0))) / gz
    ok = (disc >= 0) & (t >= 0) & np.isfinite(t)
    return np.where(ok, t, 0.0), ok


@dataclass(frozen=True)
class _Dense:
    weight_t: np.ndarray  # [in, out]
    bias: np.ndarray

    @staticmethod
    def of(layer: nn.Linear) -> _Dense:
        return _Dense(layer.weight.detach().numpy().T.copy(), layer.bias.detach().numpy().copy())

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return x @ self.weight_t + self.bias


def _leaky(x: np.ndarray, slope: float) -> np.ndarray:
    """LeakyReLU as max(x, slope·x): the same numbers for 0 ≤ slope ≤ 1 (checked when the snapshot is taken)."""
    return np.maximum(x, slope * x)


class FrozenModel:
    """A snapshot of a :class:`CatchingModel` that plans throws ``[B, 6]`` in NumPy (:meth:`timing`, :meth:`trajectory`)."""

    def __init__(self, model: CatchingModel) -> None:
        net = model.catch_time.net
        if not (isinstance(net[0], nn.Linear) and isinstance(net[2], nn.Linear) and isinstance(net[4], nn.Linear)
                and isinstance(net[1], nn.LeakyReLU) and isinstance(net[3], nn.LeakyReLU) and isinstance(net[5], nn.Tanh)):
            raise ValueError("the catch-time network is not the Dense-LeakyReLU-Dense-LeakyReLU-Dense-tanh stack of Sec. 5.3")
        self.time_layers = [_Dense.of(net[k]) for k in (0, 2, 4)]
        self.time_slopes = (float(net[1].negative_slope), float(net[3].negative_slope))
        traj = model.trajectory
        self.layers = [_Dense.of(getattr(traj, f"l{k}")) for k in range(1, 7)]
        self.slope = float(traj.act.negative_slope)
        if not all(0.0 <= a <= 1.0 for a in (self.slope, *self.time_slopes)):
            raise ValueError("the networks' LeakyReLU slopes must lie in [0, 1]")
        self.knots, self.dof = traj.knots, traj.dof
        buffers = (model.time_input.mean, model.time_input.std, model.state_input.mean, model.state_input.std)
        self.time_mean, self.time_std, self.state_mean, self.state_std = (b.detach().numpy().copy() for b in buffers)
        self.q0 = model.q0.detach().numpy().copy()
        self.t_mean = float(model.t_mean)
        self.fixed_catch_time = bool(model.fixed_catch_time)
        self._modules = list(model.modules())
        self._slots = _slots(self._modules)
        self._key = _key(model, self._modules, self._slots)

    @staticmethod
    def of(model: CatchingModel) -> FrozenModel:
        """The model's snapshot, taken anew if any of its tensors changed since the last one."""
        frozen = model.__dict__.get("_frozen_numpy")
        if frozen is None or frozen._key != _key(model, frozen._modules, frozen._slots):
            frozen = FrozenModel(model)
            model.__dict__["_frozen_numpy"] = frozen
        return frozen

    @staticmethod
    def forget(model: CatchingModel) -> None:
        """Drop the model's snapshot (after a write that no version counter sees, such as ``p.data.copy_(...)``)."""
        model.__dict__.pop("_frozen_numpy", None)

    def timing(self, throws: np.ndarray) -> dict[str, np.ndarray]:
        """:meth:`CatchingModel.timing` in NumPy: t_catch, t_base, p_catch, v_catch, ok, input_z ``[B, ...]``.
        Absurd throws overflow to inf or NaN quietly, as in torch (the planner does not serve them)."""
        with np.errstate(all="ignore"):
            return self._timing(throws)

    def _timing(self, throws: np.ndarray) -> dict[str, np.ndarray]:
        p0, v0 = throws[:, :3], throws[:, 3:]
        t_base, ok = _base_time(p0, v0)
        pb, vb = _flight(p0, v0, t_base)
        inputs = (np.concatenate([pb, vb, t_base[:, None]], 1) - self.time_mean) / self.time_std
        if self.fixed_catch_time:
            t_catch = t_base
        else:
            h = _leaky(self.time_layers[0](inputs), self.time_slopes[0])
            h = _leaky(self.time_layers[1](h), self.time_slopes[1])
            t_catch = t_base + OFFSET_SCALE * np.tanh(self.time_layers[2](h))[:, 0]
        p_catch, v_catch = _flight(p0, v0, t_catch)
        return {"t_catch": t_catch, "t_base": t_base, "p_catch": p_catch, "v_catch": v_catch, "ok": ok,
                "input_z": np.abs(inputs).max(axis=1)}

    def trajectory(self, timing: dict[str, np.ndarray]) -> np.ndarray:
        """:meth:`CatchingModel.forward`'s q ``[B, T, D]`` for the ``timing`` of the same throws."""
        state = (np.concatenate([timing["p_catch"], timing["v_catch"]], 1) - self.state_mean) / self.state_std
        t = (timing["t_catch"] - self.t_mean)[:, None]
        l1, l2, l3, l4, l5, l6 = self.layers
        h = _leaky(l1(state), self.slope)
        h = _leaky(l2(np.concatenate([h, t], 1)), self.slope)
        x = np.concatenate([h, t], 1)
        h = x + _leaky(l3(x), self.slope)
        x = np.concatenate([h, t], 1)
        h = x + _leaky(l4(x), self.slope)
        h = _leaky(l5(np.concatenate([h, t], 1)), self.slope)
        return self.q0 + l6(h).reshape(-1, self.knots, self.dof)


def _slots(modules: list[nn.Module]) -> list[tuple[dict, str]]:
    """Where each parameter and buffer lives: (its module's ``_parameters`` or ``_buffers``, name)."""
    return [(table, name) for module in modules for table in (module._parameters, module._buffers) for name in table]


def _key(model: nn.Module, modules: list[nn.Module], slots: list[tuple[dict, str]]) -> tuple:
    """What changes when the model does (:meth:`FrozenModel.of`): each tensor's (identity, storage, version), each
    recorded module's children, the activations' slopes and ``fixed_catch_time`` (lookups, not a walk of the modules)."""
    tensors = tuple((id(t), t.data_ptr(), t._version) for t in (table[name] for table, name in slots) if t is not None)
    children = tuple(id(child) for module in modules for child in module._modules.values())
    slopes = tuple(module.negative_slope for module in modules if type(module) is nn.LeakyReLU)
    return tensors, children, slopes, model.__dict__.get("fixed_catch_time")

"""Data-parallel training on torch.distributed: the ranks of a run, their shares of the batch, their agreement.

Every rank samples the whole global batch from the run's generator and computes its contiguous slice of it end to
end (the model, the layer's forward and backward, the task loss). Its loss is its share of the batch sum of the
single-process total, Σ_k w_k Σ_{b∈slice} term_k[b] / B, so that the gradients *summed* over the ranks (one
all-reduce, SUM) are the single-process gradient: the preconditioned gradient reaching the weights is a sum over
the batch (docs/layer.md, "Batch semantics"), which averaging, as DistributedDataParallel does, would divide by the
number of ranks. Every decision (stop, diverge) is taken on reduced values, so that all ranks take it at the same
step. docs/training.md describes the whole.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from bandprec._native import kernels
from bandprec.errors import BandprecError

__all__ = ["PeerFailure", "Ranks", "joined", "process_group", "rank_environment", "ranks"]


class PeerFailure(BandprecError, RuntimeError):
    """Another rank failed or went away; this rank ends quietly (the failing rank reports the cause)."""


@dataclass(frozen=True)
class Ranks:
    """This process's rank among ``world`` ranks (one rank: everything is local)."""

    rank: int = 0
    world: int = 1

    @property
    def lead(self) -> bool:
        """Whether this rank writes the run's files and prints (rank 0)."""
        return self.rank == 0

    def share(self, batch: int) -> slice:
        """This rank's contiguous slice of a global batch of ``batch`` samples (sizes differ by at most one)."""
        bounds = np.linspace(0, batch, self.world + 1).round().astype(int)
        return slice(int(bounds[self.rank]), int(bounds[self.rank + 1]))

    def sum(self, values: torch.Tensor) -> torch.Tensor:
        """``values`` summed over the ranks, in place (float64 on CPU; a no-op on one rank)."""
        if self.world > 1:
            if dist.get_backend() == "nccl":  # NCCL reduces GPU tensors only
                on_gpu = values.to(f"cuda:{torch.cuda.current_device()}")
                _collective(dist.all_reduce, on_gpu, op=dist.ReduceOp.SUM)
                values.copy_(on_gpu.cpu())
            else:
                _collective(dist.all_reduce, values, op=dist.ReduceOp.SUM)
        return values

    def any(self, flag: bool) -> bool:
        """Whether ``flag`` holds on any rank."""
        if self.world == 1:
            return bool(flag)
        return bool(self.sum(torch.tensor([float(bool(flag))], dtype=torch.float64)).item() > 0)

    def gather(self, value: Any) -> list[Any]:
        """``value`` of every rank, in rank order (picklable objects)."""
        if self.world == 1:
            return [value]
        out: list[Any] = [None] * self.world
        _collective(dist.all_gather_object, out, value)
        return out

    def broadcast(self, value: Any) -> Any:
        """Rank 0's ``value``, on every rank (picklable objects)."""
        if self.world == 1:
            return value
        box = [value if self.lead else None]
        _collective(dist.broadcast_object_list, box, src=0)
        return box[0]

    def first(self, problem: str | None) -> str | None:
        """The first rank's problem (a message), if any rank has one: the same on every rank."""
        if self.world == 1 or not self.any(problem is not None):  # one small all-reduce; messages only then
            return problem
        return next((p for p in self.gather(problem) if p is not None), None)

    def sum_gradients(self, params: list[torch.Tensor], problem: str | None) -> str | None:
        """Sum the parameters' gradients over the ranks (one all-reduce); returns the first rank's ``problem``
        (its backward failed), if any. A parameter without a gradient on every rank keeps none."""
        if self.world == 1:
            return problem
        grads = [p.grad.detach().reshape(-1).to(torch.float64) if p.grad is not None
                 else torch.zeros(p.numel(), dtype=torch.float64) for p in params]
        flags = [float(p.grad is not None) for p in params] + [float(problem is not None)]
        flat = self.sum(torch.cat(grads + [torch.tensor(flags, dtype=torch.float64)]))
        if flat[-1] > 0:
            return self.first(problem)
        offset = 0
        for i, p in enumerate(params):
            size = p.numel()
            if flat[-1 - len(params) + i] > 0:
                p.grad = flat[offset:offset + size].view_as(p).to(p.dtype).clone()
            offset += size
        return None

    def concatenate(self, batch: int, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
        """Per-sample numbers of this rank's slice (arrays of its length), joined over the ranks in batch order
        into arrays of ``batch`` (float64; one all-reduce)."""
        if self.world == 1:
            return arrays
        share = self.share(batch)
        joined = torch.zeros(len(arrays), batch, dtype=torch.float64)
        for i, a in enumerate(arrays):
            joined[i, share] = torch.as_tensor(np.asarray(a, dtype=np.float64))
        return tuple(self.sum(joined).numpy())

    def lead_first(self, fn: Any, *args: Any) -> Any:
        """``fn(*args)`` run on rank 0 only, its result broadcast; an error there is raised on rank 0 and ends
        the other ranks quietly (:class:`PeerFailure`)."""
        if self.world == 1:
            return fn(*args)
        outcome: tuple[bool, Any] = (True, None)
        error: BaseException | None = None
        if self.lead:
            try:
                outcome = (True, fn(*args))
            except Exception as exc:
                error, outcome = exc, (False, None)
        ok, value = self.broadcast(outcome)
        if error is not None:
            raise error
        if not ok:
            raise PeerFailure("rank 0 failed")
        return value


def _collective(fn: Any, *args: Any, **kwargs: Any) -> None:
    """Run a collective; a peer that failed or went away raises :class:`PeerFailure`."""
    try:
        fn(*args, **kwargs)
    except (RuntimeError, dist.DistError) as exc:
        raise PeerFailure(f"another rank went away ({str(exc).strip().splitlines()[0] if str(exc).strip() else exc})") from None


def ranks() -> Ranks:
    """The ranks of the current process group (one rank if none is initialized)."""
    if dist.is_available() and dist.is_initialized():
        return Ranks(dist.get_rank(), dist.get_world_size())
    return Ranks()


def rank_environment() -> dict[str, int] | None:
    """``RANK``, ``WORLD_SIZE`` and ``LOCAL_WORLD_SIZE`` as set by torchrun or ``bandprec train --nproc``; None outside one."""
    if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
        return None
    try:
        env = {k: int(os.environ[k]) for k in ("RANK", "WORLD_SIZE")}
        env["LOCAL_WORLD_SIZE"] = int(os.environ.get("LOCAL_WORLD_SIZE", env["WORLD_SIZE"]))
    except ValueError:
        raise BandprecError(f"RANK and WORLD_SIZE must be integers, got {os.environ['RANK']!r}, "
                            f"{os.environ['WORLD_SIZE']!r}") from None
    return env


@contextlib.contextmanager
def process_group() -> Iterator[Ranks]:
    """The process group of a launched rank, from torchrun's environment (gloo on CPU, NCCL with GPUs; the
    environment variable ``BANDPREC_DIST_BACKEND`` chooses another); outside a launch, one rank. Each rank's
    Pinocchio threads default to the machine's cores shared by the local ranks."""
    env = rank_environment()
    if env is None or env["WORLD_SIZE"] == 1 or (dist.is_available() and dist.is_initialized()):
        yield ranks()
        return
    if "BANDPREC_THREADS" not in os.environ:
        cores = kernels.usable_cores()
        os.environ["BANDPREC_THREADS"] = str(max(1, cores // max(1, env["LOCAL_WORLD_SIZE"])))
    _die_with_parent()
    backend = os.environ.get("BANDPREC_DIST_BACKEND") or ("nccl" if torch.cuda.is_available() else "gloo")
    if backend == "nccl":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")) % max(1, torch.cuda.device_count()))
    try:
        dist.init_process_group(backend)
    except (RuntimeError, ValueError, dist.DistError) as exc:
        raise PeerFailure(f"rank {env['RANK']} could not join its process group: {exc}") from None
    _joined[0] = True
    try:
        yield ranks()
        with contextlib.suppress(Exception):
            dist.barrier()  # leave together: a rank that ends early looks like a failed one to the launcher
    finally:
        with contextlib.suppress(Exception):
            dist.destroy_process_group()


_joined = [False]


def joined() -> bool:
    """Whether this process joined a process group of several ranks through :func:`process_group`."""
    return _joined[0]


def _die_with_parent() -> None:
    """Linux: SIGTERM (a graceful stop) when the launcher goes away, so that no rank is left behind."""
    with contextlib.suppress(Exception):
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG

"""Nothing hidden: importing bandprec changes nothing process-wide, and a layer keeps nothing across calls.

The import is watched in a fresh process: its environment before and after, and every symbol looked up
through ctypes (Python's audit event ``ctypes.dlsym``), so a ``mallopt`` call on import would show. The
layer is called from several threads at once with batches of mixed sizes; each result must equal the
same call made alone.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import bandprec
from bandprec.model import robots

WATCH = """
import json, os, sys
looked_up = []
def hook(event, args):
    if event == "ctypes.dlsym":
        looked_up.append(str(args[-1]))
sys.addaudithook(hook)
import torch
before = dict(os.environ)
import bandprec, bandprec_catching, bandprec_reaching
after = dict(os.environ)
if sys.argv[1] == "call":
    bandprec.keep_freed_memory()
print(json.dumps({"changed": sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k)),
                  "looked_up": looked_up}))
"""


def _watch(call: bool) -> dict:
    # a plain environment: nothing that bandprec would leave alone because it is set already
    env = {"PATH": "/usr/bin:/bin", **{k: os.environ[k] for k in ("PYTHONPATH",) if k in os.environ}}
    out = subprocess.run([sys.executable, "-c", WATCH, "call" if call else "import"], env=env, capture_output=True,
                         text=True, check=True, timeout=120)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_import_sets_no_environment_variable_and_no_allocator_setting():
    seen = _watch(call=False)
    assert seen["changed"] == []
    assert "mallopt" not in seen["looked_up"]


def test_the_watch_sees_the_explicit_allocator_call():
    """The check above can fail: the explicit call is seen."""
    assert "mallopt" in _watch(call=True)["looked_up"]


ROBOT = robots.ur10()
START = np.array([0.0, -1.2, 1.6, -1.97, -1.57, 0.0])


def _call(layer: bandprec.DynamicsLayer, q_np: np.ndarray) -> np.ndarray:
    q = torch.tensor(q_np, requires_grad=True)
    q_out, losses = layer(q, torch.tensor(np.broadcast_to(START, (len(q_np), 6)).copy()))
    (sum(losses.values()).sum() + 1e3 * (q_out[:, -1] - torch.tensor(START + 0.2)).square().sum()).backward()
    return q.grad.numpy()


@settings(max_examples=3, deadline=None)
@given(arrays(np.float64, st.tuples(st.integers(1, 4), st.just(12), st.just(6)), elements=st.floats(-0.01, 0.01)))
def test_a_layer_keeps_nothing_across_calls(steps):
    """The same call gives the same gradient whatever the layer saw before, even the very same samples moved
    along their own steps (which a StepMemory, passed explicitly, would learn from)."""
    layer = bandprec.DynamicsLayer(ROBOT, dt=0.008)
    q_np = START + np.cumsum(steps, axis=1)
    fresh = _call(layer, q_np)
    for _ in range(3):  # plain SGD on the trajectory itself: what a memory would learn from
        q_np = q_np - 1.0 * _call(layer, q_np)
    again = bandprec.DynamicsLayer(ROBOT, dt=0.008)
    np.testing.assert_array_equal(_call(layer, q_np), _call(again, q_np))
    assert np.isfinite(fresh).all()


def test_the_memory_is_the_callers_and_learns_from_its_own_steps():
    """With an explicit memory a per-instance loop's radius grows or shrinks; the layer's next plain call is
    unaffected by it."""
    layer = bandprec.DynamicsLayer(ROBOT, dt=0.008)
    memory = layer.new_memory()
    q_np = np.broadcast_to(START, (1, 12, 6)).copy()
    radii = []
    for _ in range(4):
        q = torch.tensor(q_np, requires_grad=True)
        q_out, losses = layer(q, torch.tensor(START[None]), memory=memory)
        (sum(losses.values()).sum() + 1e3 * (q_out[:, -1] - torch.tensor(START + 0.2)).square().sum()).backward()
        q_np = q_np - q.grad.numpy()
        radii.append(memory._samples[0].radius)
        assert memory.last_steps is not None and memory.last_steps.steps.shape == (1, 72)
    assert len(set(radii)) > 1  # it learned: the radius moved
    np.testing.assert_array_equal(_call(layer, q_np), _call(bandprec.DynamicsLayer(ROBOT, dt=0.008), q_np))


def test_one_layer_shared_by_threads_with_mixed_batch_sizes():
    layer = bandprec.DynamicsLayer(ROBOT, dt=0.008)
    rng = np.random.default_rng(7)
    batches = [START + np.cumsum(rng.normal(0, 0.004, (b, 12, 6)), axis=1) for b in (1, 3, 2, 4, 1, 5, 2, 3)]
    alone = [_call(layer, q) for q in batches]
    results: dict[int, np.ndarray] = {}
    errors: list[BaseException] = []

    def work(k: int) -> None:
        try:
            for _ in range(3):
                results[k] = _call(layer, batches[k])
                np.testing.assert_array_equal(results[k], alone[k])
        except BaseException as exc:  # collected: an assert in a thread would otherwise pass unseen
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(len(batches))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors[0]
    assert len(results) == len(batches)

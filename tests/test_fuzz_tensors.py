"""Crafted tensors in model and checkpoint files (issue 27, item 5): bounded loads.

``torch.load`` builds a tensor of any shape over a small storage without allocating it: a stride of 0 (or any
overlapping strides) lets a file of a few hundred KB hold a "tensor" of GBs, which the checksum, the finiteness check
or the copy into the model then allocates in full. ``load_checkpoint`` refuses every tensor whose elements overlap,
naming the file and the tensor, before anything reads it; a dense tensor, contiguous or not, loads as saved. A zip
record stored compressed (which ``torch.save`` never writes, and which would inflate) is refused too.

The crafted shapes here span 10¹² elements or more, far beyond any memory: a load that tried to allocate one would
fail with a RuntimeError (not a CheckpointError), so the tests see it.
"""

from __future__ import annotations

import io
import shutil
import zipfile
from pathlib import Path

import pytest
import torch
from _fuzz import examples, run_here
from _toy import Toy
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import bandprec
from bandprec.errors import CorruptFileError
from bandprec.training import train as tr
from bandprec.training.rundir import load_checkpoint, load_run, save_atomic

SETTINGS = settings(max_examples=examples(5), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(autouse=True)
def toy_registered():
    bandprec.register_task("toy", Toy)


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory) -> Path:
    bandprec.register_task("toy", Toy)
    run = tmp_path_factory.mktemp("fuzz-tensors") / "run"
    tr.train(tr.resolve_config({"task": "toy", "steps": 2, "checkpoint_every": 1}), run, progress=False)
    return run


@st.composite
def overlapping(draw: st.DrawFn) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """A shape and strides whose elements overlap, of at least 10¹² elements (any attempt to allocate it fails at
    once): a dimension of 10¹³–10¹⁵ with stride 0 among small ones, or two dimensions of 10⁶–2·10⁶ with strides 1
    or 2 (a storage of at most 6·10⁶ elements)."""
    if draw(st.booleans()):
        small = draw(st.lists(st.tuples(st.integers(1, 50), st.integers(0, 2)), max_size=2))
        dims = [*small]
        dims.insert(draw(st.integers(0, len(small))), (draw(st.integers(10**13, 10**15)), 0))
        return tuple(n for n, _ in dims), tuple(s for _, s in dims)
    sizes = draw(st.lists(st.integers(10**6, 2 * 10**6), min_size=2, max_size=2))
    strides = draw(st.lists(st.integers(1, 2), min_size=2, max_size=2))
    return tuple(sizes), tuple(strides)


def _crafted(shape: tuple[int, ...], strides: tuple[int, ...], dtype: torch.dtype = torch.float16) -> torch.Tensor:
    """A view of ``shape`` and ``strides`` over the smallest storage that holds it (zeros)."""
    extent = 1 + sum((n - 1) * s for n, s in zip(shape, strides))
    return torch.zeros(extent, dtype=dtype).as_strided(shape, strides)


@pytest.mark.parametrize("name", ["model.pt", "checkpoint.pt"])
def test_a_tensor_with_overlapping_elements_is_refused_by_name(toy_run, tmp_path, name):
    data = load_checkpoint(toy_run / name)
    keys = sorted(data["model"])
    path = tmp_path / name

    @SETTINGS
    @given(layout=overlapping(), key=st.sampled_from(keys))
    def check(layout, key) -> None:
        shape, strides = layout
        # torch.save keeps the view as it is (save_atomic's checksum would expand it: a crafted file needs none)
        torch.save({**data, "model": {**data["model"], key: _crafted(shape, strides)}}, path)
        assert path.stat().st_size < 16 << 20  # a small file …
        with pytest.raises(CorruptFileError) as info:  # … that names what is wrong, before anything is allocated
            load_checkpoint(path)
        message = str(info.value)
        assert str(path) in message and f"'model/{key}'" in message and "overlap" in message

    check()


def test_an_expanded_optimizer_state_is_refused(toy_run, tmp_path):
    data = load_checkpoint(toy_run / "checkpoint.pt")
    index, name = 0, "momentum_buffer"  # SGD's state with momentum: one buffer per parameter
    data["optimizer"]["state"][index] = {name: torch.zeros(1, dtype=torch.float64).expand(10**12)}
    torch.save(data, tmp_path / "checkpoint.pt")
    with pytest.raises(CorruptFileError, match=rf"'optimizer/state/{index}/{name}' is not a dense tensor"):
        load_checkpoint(tmp_path / "checkpoint.pt")


def test_dense_tensors_in_any_layout_load_as_saved(toy_run, tmp_path):
    """The check refuses overlap, not layout: a transposed (non-contiguous, dense) copy of a weight loads the same."""
    data = load_checkpoint(toy_run / "model.pt")
    key = next(k for k, v in data["model"].items() if v.ndim == 2)
    weight = data["model"][key]
    data["model"][key] = weight.t().contiguous().t()
    assert not data["model"][key].is_contiguous()
    run = tmp_path / "run"
    shutil.copytree(toy_run, run)
    save_atomic(data, run / "model.pt")
    _, _, model = load_run(run)
    torch.testing.assert_close(model.state_dict()[key], weight, rtol=0, atol=0)


def test_bandprec_eval_refuses_a_crafted_model_in_one_line(toy_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(toy_run, run)
    data = load_checkpoint(run / "model.pt")
    key = next(k for k, v in data["model"].items() if v.ndim == 2)
    data["model"][key] = _crafted((10**7, 10**8), (0, 1))  # 8 PB as float64, in a file of a few KB
    torch.save(data, run / "model.pt")
    code, out, err = run_here(["eval", str(run)])
    assert code == 2 and out == ""
    assert err.startswith(f"bandprec: error: {run / 'model.pt'} is not a readable bandprec checkpoint: its tensor "
                          f"'model/{key}' is not a dense tensor") and err.count("\n") == 1


def test_a_compressed_record_is_refused(toy_run, tmp_path):
    """torch.load reads deflated records, which inflate ~1000-fold: a bandprec file's records are stored."""
    source = zipfile.ZipFile(toy_run / "model.pt")
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for info in source.infolist():
            archive.writestr(info.filename, source.read(info.filename))
    path = tmp_path / "model.pt"
    path.write_bytes(buffer.getvalue())
    with pytest.raises(CorruptFileError, match=r"model.pt is not a readable bandprec checkpoint: its record .* is "
                       r"compressed \(method 8\)"):
        load_checkpoint(path)


def test_the_catching_planner_refuses_a_crafted_model(tmp_path):
    catching = pytest.importorskip("bandprec_catching")
    from bandprec_catching.plan.planner import SHIPPED_MODEL, Catcher

    data = load_checkpoint(Path(catching.__file__).parent / SHIPPED_MODEL)
    data["model"]["trajectory.l6.weight"] = _crafted((10**9, 150), (0, 1))
    torch.save(data, tmp_path / "catcher.pt")
    with pytest.raises(CorruptFileError, match=r"catcher.pt is not a readable .* 'model/trajectory.l6.weight'"):
        Catcher.load(tmp_path / "catcher.pt")

"""The task registry: register_task, entry-point discovery, broken plugins, unknown names."""

from __future__ import annotations

import sys
import textwrap

import pytest
import torch
from _toy import Toy

import bandprec
from bandprec import tasks
from bandprec.tasks import registry


@pytest.fixture
def clean_registry(monkeypatch):
    monkeypatch.setattr(registry, "_registry", {})
    monkeypatch.setattr(registry, "_descriptions", {})
    monkeypatch.setattr(registry, "_failed", {})
    monkeypatch.setattr(registry, "_warned_modules", set())


def _fake_distribution(root, name, entry_points, modules):
    """A distribution importlib.metadata finds on sys.path: a .dist-info folder plus modules."""
    info = root / f"{name}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
    lines = "\n".join(f"{k} = {v}" for k, v in entry_points.items())
    (info / "entry_points.txt").write_text(f"[bandprec.tasks]\n{lines}\n")
    for module, source in modules.items():
        (root / f"{module}.py").write_text(textwrap.dedent(source))


def test_register_and_load(clean_registry):
    bandprec.register_task("toy", Toy)
    assert bandprec.available_tasks()["toy"] == "toy task for tests"
    task = bandprec.load_task("toy", knots=3)
    assert isinstance(task, Toy) and task.options["knots"] == 3


def test_unknown_task_lists_known_ones(clean_registry):
    bandprec.register_task("toy", Toy)
    with pytest.raises(tasks.UnknownTaskError, match=r"unknown task 'nope'; known tasks: .*toy"):
        bandprec.load_task("nope")


def test_unknown_option_is_named(clean_registry):
    bandprec.register_task("toy", Toy)
    with pytest.raises(ValueError, match=r"unknown options \['colour'\].*known: \['knots'\]"):
        bandprec.load_task("toy", colour="red")


def test_bad_registrations(clean_registry):
    with pytest.raises(ValueError, match="identifier"):
        bandprec.register_task("not a name", Toy)
    with pytest.raises(ValueError, match="not callable"):
        bandprec.register_task("x", 42)
    bandprec.register_task("notask", lambda: object())
    with pytest.raises(ValueError, match="not a bandprec.Task"):
        bandprec.load_task("notask")


def test_entry_point_discovery_and_broken_plugin(clean_registry, tmp_path, monkeypatch):
    _fake_distribution(
        tmp_path,
        "fake_bandprec_plugins",
        {"faketoy": "fake_toy_plugin:FakeToy", "broken": "fake_broken_plugin:Task"},
        {
            "fake_toy_plugin": """
                import sys
                sys.path.insert(0, %r)
                from _toy import Toy
                class FakeToy(Toy):
                    description = "a task found through its entry point"
            """ % str(__import__("pathlib").Path(__file__).parent),  # noqa: UP031
            "fake_broken_plugin": "raise ImportError('this plugin is broken on purpose')\n",
        },
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.warns(UserWarning, match=r"task plugin 'broken' \(fake_broken_plugin:Task\) failed to load.*broken on purpose"):
        known = bandprec.available_tasks()
    assert known["faketoy"] == "a task found through its entry point"
    assert "broken" not in known
    assert type(bandprec.load_task("faketoy")).__name__ == "FakeToy"  # no second warning (error on warnings)
    with pytest.raises(tasks.UnknownTaskError, match=r"the plugin of task 'broken' failed to load: ImportError: "
                                                     "this plugin is broken on purpose"):
        bandprec.load_task("broken")
    for mod in ("fake_toy_plugin", "fake_broken_plugin"):
        sys.modules.pop(mod, None)


def test_installed_reaching_plugin_is_discovered():
    assert "reaching" in bandprec.available_tasks()


def test_a_task_class_with_the_hooks_the_schedule_replaced_is_refused():
    with pytest.raises(TypeError, match=r"defines after_step, weights, hooks of an older bandprec.*schedule\(\)"):

        class Old(Toy):
            def weights(self, step):
                return {}

            def after_step(self, step, terms, optimizer):
                pass


def test_learning_rate_factors_and_groups_are_checked(tmp_path, monkeypatch):
    from _toy import ToySchedule

    import bandprec.training.train as tr

    bandprec.register_task("toy", Toy)
    config = tr.resolve_config({"task": "toy", "steps": 2})
    monkeypatch.setattr(Toy, "param_groups", lambda self, model: [{"params": list(model.parameters()), "lr_scale": 2.0}])
    with pytest.raises(ValueError, match="sets 'lr_scale', which bandprec no longer reads"):
        tr.train(config, tmp_path / "a", progress=False)
    monkeypatch.setattr(Toy, "param_groups", lambda self, model: [{"params": list(model.parameters()), "name": "all"}])
    monkeypatch.setattr(ToySchedule, "lr_factors", lambda self, step: {"al": 0.5})
    with pytest.raises(ValueError, match=r"factors for \['al'\], which name no parameter group.*\['all'\]"):
        tr.train(config, tmp_path / "b", progress=False)
    monkeypatch.setattr(ToySchedule, "lr_factors", lambda self, step: {"all": 0.0})  # the group is held still
    result = tr.train(config, tmp_path / "c", progress=False)
    torch.manual_seed(config.seed)
    initial = Toy().build_model().state_dict()
    assert all(torch.equal(v, initial[k]) for k, v in result.model.state_dict().items())
    lrs = [line.split(",")[1] for line in (tmp_path / "c" / "log.csv").read_text().splitlines()[1:]]
    assert lrs == ["0.0001", "0.0001"]  # the log's lr is the scheduled one, before a group's factor

"""Values typed at the command line: ``bandprec train -o KEY=VALUE`` task options, and the numeric flags' ranges.

A task option's text is read as the option's declared type (:class:`bandprec.tasks.Option`): a string option
takes the text as it is, a boolean ``true``/``false`` (or yes/no, on/off), anything else JSON (``100``,
``[-3, 0.3]``, ``{"r_ball": 0.0375}``); ``KEY.SUB=VALUE`` sets one entry of a mapping option. Every option
set is checked against the task's option schema before the run starts, its problems named in the flag's words.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

from bandprec.errors import CommandError, ConfigError
from bandprec.tasks.options import Option

__all__ = ["FLAG_BOUNDS", "check_flags", "parse_value", "task_options"]

_TRUE, _FALSE = ("true", "yes", "on"), ("false", "no", "off")


#: The numeric flags of ``bandprec train`` checked before the run: attribute → (flag, the smallest value, strict).
FLAG_BOUNDS: dict[str, tuple[str, float, bool]] = {
    "steps": ("--steps", 0, False), "batch_size": ("--batch-size", 0, True), "lr": ("--lr", 0, True),
    "lr_decay_every": ("--lr-decay-every", 0, True), "workers": ("--workers", 0, False),
}


def check_flags(args: argparse.Namespace) -> None:
    """Refuse a numeric flag out of its range (:data:`FLAG_BOUNDS`), in the flag's words (:class:`CommandError`)."""
    for key, (flag, low, strict) in FLAG_BOUNDS.items():
        value = getattr(args, key, None)
        if value is None:
            continue
        kind = "integer" if isinstance(value, int) else "number"
        if not math.isfinite(value) or not (value > low if strict else value >= low):
            words = "a positive" if strict else "a non-negative"
            raise CommandError(f"{flag} must be {words} {kind}, got {value!r}")


def _kinds(spec: Option | None) -> tuple[type, ...]:
    if spec is None:
        return (object,)
    return spec.type if isinstance(spec.type, tuple) else (spec.type,)


def parse_value(text: str, spec: Option | None) -> Any:
    """``text`` as a value of the option ``spec`` (None: no spec, JSON where it parses, else the text)."""
    kinds, low = _kinds(spec), text.strip().lower()
    if low in ("null", "none") and (spec is None or spec.none or object in kinds):
        return None
    if set(kinds) == {str}:
        return text
    if bool in kinds and low in _TRUE + _FALSE:
        return low in _TRUE
    try:
        value = json.loads(text)
    except ValueError:
        return text  # a plain word: the schema check below says whether a string may stand here
    if str in kinds and isinstance(value, (bool, int, float)) and not ({bool, int, float} & set(kinds)):
        return text  # "1" for a string option stays the string "1"
    return value


def _sub_spec(spec: Option | None, key: str) -> Option | None:
    """The spec of entry ``key`` of a mapping option."""
    if spec is None:
        return None
    if spec.fields is not None:
        return spec.fields.get(key)
    return spec.values


def task_options(task: str, pairs: Sequence[str], base: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` (the config's task options) with the ``-o KEY=VALUE`` ``pairs`` of task ``task`` set, checked.

    Raises :class:`~bandprec.errors.CommandError` for a malformed pair or an unknown option, and
    :class:`~bandprec.errors.ConfigError` (one line per problem) for values the option schema refuses. An
    unknown task is left to :func:`bandprec.tasks.load_task`, which names the known ones."""
    from bandprec.tasks import registry

    registry.available_tasks()
    factory = registry._registry.get(task)
    defaults: Mapping[str, Any] = getattr(factory, "default_options", None) or {}
    specs: Mapping[str, Option] = factory.option_specs() if hasattr(factory, "option_specs") else {}
    out = copy.deepcopy(dict(base))
    touched: list[str] = []
    for pair in pairs:
        key, sep, text = pair.partition("=")
        key = key.strip()
        if not sep or not key:
            raise CommandError(f"-o/--option takes KEY=VALUE, got {pair!r}")
        top, *path = key.split(".")
        if defaults and top not in defaults:
            raise CommandError(f"-o {key}: task {task} has no option {top!r}; its options: {', '.join(sorted(defaults))}")
        touched.append(top)
        if not path:
            out[top] = parse_value(text, specs.get(top))
            continue
        spec, node = specs.get(top), out.setdefault(top, copy.deepcopy(defaults.get(top, {})))
        for i, part in enumerate(path):
            if not isinstance(node, dict):
                raise CommandError(f"-o {key}: {'.'.join([top, *path[:i]])} is not a mapping option")
            spec = _sub_spec(spec, part)
            if i == len(path) - 1:
                node[part] = parse_value(text, spec)
            else:
                node = node.setdefault(part, {})
    problems = [p for k in dict.fromkeys(touched) if k in specs for p in specs[k].problems(k, out[k])]
    if problems:
        raise ConfigError("\n".join(f"-o {p}" for p in problems))
    return out

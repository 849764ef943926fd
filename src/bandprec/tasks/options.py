"""Task options: their declared types and bounds (:class:`Option`), checked when a task is made."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

__all__ = ["Option", "option_problems"]


_TYPE_NAMES: dict[type, str] = {
    bool: "true or false", int: "an integer", float: "a number", str: "a string", list: "a list", dict: "a mapping",
}


def _is(value: Any, kind: type) -> bool:
    """Whether ``value`` is of the option type ``kind`` (see :class:`Option`)."""
    if kind is object:
        return True
    if kind is bool:
        return isinstance(value, bool)
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if kind is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind is list:
        return isinstance(value, (list, tuple))
    if kind is dict:
        return isinstance(value, Mapping)
    return isinstance(value, kind)


@dataclass(frozen=True)
class Option:
    """The declared type and bounds of a task option, or of an item or a key inside one.

    ``type``: ``bool``, ``int``, ``float`` (an int is accepted too; finite unless ``finite`` is
    false), ``str``, ``list``
    (a list or tuple), ``dict`` (a mapping with string keys), another class, a tuple of these,
    or ``object`` (anything). A bool is never an int or a float. ``low``/``high``: inclusive
    bounds of a number, ``above``: an exclusive lower bound; ``choices``: the allowed values;
    ``none``: None (JSON null) is allowed too. A list: ``length`` (exact, or ``(min, max)``) and
    ``item`` (the spec of every item). A mapping: ``fields`` (the spec of each key; other keys are
    refused, and all must be present except those in ``optional``, or all if ``optional`` is True)
    or ``values`` (the spec of every value, any keys). ``check``: a last test on a value that
    passed the others, returning a problem (completing "NAME ...") or None.
    """

    type: type | tuple[type, ...] = object
    low: float | None = None
    high: float | None = None
    above: float | None = None
    choices: tuple[Any, ...] | None = None
    none: bool = False
    length: int | tuple[int, int] | None = None
    item: Option | None = None
    fields: Mapping[str, Option] | None = None
    optional: bool | tuple[str, ...] = ()
    values: Option | None = None
    check: Callable[[Any], str | None] | None = None
    finite: bool = True

    @classmethod
    def like(cls, default: Any) -> Option:
        """The loose spec inferred from a default (for options a task declares no spec for): the
        default's kind (a bool, a number, a string, a list, a mapping); a default of None allows anything."""
        for kind in (bool, float, str, list, dict):
            if default is not None and _is(default, kind):
                return cls(kind, finite=False)
        return cls()

    def describe(self) -> str:
        """What a valid value is, in words ("an integer in [1, 2000]")."""
        kinds = self.type if isinstance(self.type, tuple) else (self.type,)
        if self.choices is not None:
            text = f"one of {list(self.choices)}"
        else:
            text = " or ".join(_TYPE_NAMES.get(k, "anything" if k is object else f"a {k.__name__}") for k in kinds)
        if self.low is not None and self.high is not None:
            text += f" in [{self.low:g}, {self.high:g}]"
        elif self.low is not None:
            text += f" ≥ {self.low:g}"
        elif self.high is not None:
            text += f" ≤ {self.high:g}"
        if self.above is not None:
            text += f" > {self.above:g}"
        if isinstance(self.length, int):
            text += f" of {self.length} items"
        elif self.length is not None:
            text += f" of {self.length[0]} to {self.length[1]} items"
        return text + (", or null" if self.none else "")

    def problems(self, name: str, value: Any) -> list[str]:
        """One line per way ``value`` violates the spec, each naming ``name`` (``a.b`` and ``a[2]`` inside)."""
        if value is None:
            return [] if self.none or self.type is object else [f"{name} must be {self.describe()}, got None"]
        kinds = self.type if isinstance(self.type, tuple) else (self.type,)
        if not any(_is(value, k) for k in kinds):
            return [f"{name} must be {self.describe()}, got {value!r} ({type(value).__name__})"]
        if self.choices is not None and not any(value == c and type(value) is type(c) for c in self.choices):
            return [f"{name} must be {self.describe()}, got {value!r}"]
        if any(k in (int, float) for k in kinds) and _is(value, float) and (
            (self.finite and not math.isfinite(value))
            or (self.low is not None and value < self.low)
            or (self.high is not None and value > self.high)
            or (self.above is not None and not value > self.above)
        ):
            return [f"{name} must be {self.describe()}, got {value!r}"]
        out: list[str] = []
        if _is(value, list) and not isinstance(value, str):
            n = len(value)
            lo, hi = (self.length, self.length) if isinstance(self.length, int) else (self.length or (0, math.inf))
            if not lo <= n <= hi:
                return [f"{name} must be {self.describe()}, got {n} items: {list(value)!r}"]
            if self.item is not None:
                for i, x in enumerate(value):
                    out += self.item.problems(f"{name}[{i}]", x)
        if _is(value, dict):
            out += self._mapping_problems(name, value)
        if not out and self.check is not None:
            problem = self.check(value)
            if problem:
                out.append(f"{name} {problem}")
        return out

    def _mapping_problems(self, name: str, value: Mapping[Any, Any]) -> list[str]:
        bad = sorted(repr(k) for k in value if not isinstance(k, str))
        if bad:
            return [f"{name} must have string keys, got {', '.join(bad)}"]
        out: list[str] = []
        if self.fields is not None:
            unknown = sorted(set(value) - set(self.fields))
            if unknown:
                out.append(f"unknown {name} option(s) {unknown}; known: {sorted(self.fields)}")
            optional = set(self.fields) if self.optional is True else set(self.optional or ())
            missing = sorted(set(self.fields) - set(value) - optional)
            if missing:
                out.append(f"{name} lacks {missing} (it needs {sorted(set(self.fields) - optional)})")
            for key, spec in self.fields.items():
                if key in value:
                    out += spec.problems(f"{name}.{key}", value[key])
        if self.values is not None:
            for key, x in value.items():
                out += self.values.problems(f"{name}.{key}", x)
        return out


def option_problems(schema: Mapping[str, Option], options: Mapping[str, Any]) -> list[str]:
    """The problems of ``options`` against ``schema``, one line each (options without a spec are not checked)."""
    out: list[str] = []
    for key, value in options.items():
        if key in schema:
            out += schema[key].problems(key, value)
    return out

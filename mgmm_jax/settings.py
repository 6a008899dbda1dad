"""Planner settings by name: `search.batch=128` style overrides of the frozen planner configs
(`--set` of the command lines) and the list of every setting with its default
(`--list-settings`).

A setting is a dotted path through the config dataclasses (`DromosConfig.search.batch`,
`DromosConfig.search.steer.reverse`, `DromosConfig.roadmap.samples`, ...). Values are parsed
by the type of the field's default: int, float, bool (true/false/1/0/yes/no), str, or a
tuple of numbers (`1.2,3.0`). A wrong name or value is an `MgmmError` that names it and, for
a wrong name, lists the known ones.
"""

from __future__ import annotations

import dataclasses
import math

from mgmm_jax.errors import MgmmError

_TRUE, _FALSE = {"true", "1", "yes", "on"}, {"false", "0", "no", "off"}


def _leaves(config, prefix: str = ""):
    """(dotted name, value, field) of every non-dataclass field, depth first."""
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            yield from _leaves(value, name + ".")
        else:
            yield name, value, f


def list_settings(config) -> list[tuple[str, object]]:
    """[(dotted name, value)] of every setting of `config`, in declaration order."""
    return [(name, value) for name, value, _ in _leaves(config)]


def _parse(name: str, text: str, default):
    text = text.strip()
    try:
        if isinstance(default, bool):
            low = text.lower()
            if low in _TRUE:
                return True
            if low in _FALSE:
                return False
            raise ValueError("expected true or false")
        if isinstance(default, int):
            return int(text)
        if isinstance(default, float):
            value = float(text)
            if not math.isfinite(value):
                raise ValueError("not finite")
            return value
        if isinstance(default, tuple):
            kind = type(default[0]) if default else float
            parts = tuple(kind(p) for p in text.split(","))
            if len(parts) != len(default):
                raise ValueError(f"expected {len(default)} comma-separated values")
            return parts
        if isinstance(default, str) or default is None:
            return text
    except ValueError as exc:
        raise MgmmError(f"setting {name}={text!r}: {exc} (the default is {default!r})") from None
    raise MgmmError(f"setting {name}: a {type(default).__name__} cannot be set by name")


def apply_settings(config, assignments):
    """A copy of `config` with every "dotted.name=value" of `assignments` applied.

    Raises:
        MgmmError: a malformed assignment, an unknown name (the known ones listed), a value
            that does not parse, or one the config itself refuses.
    """
    known = {name: value for name, value, _ in _leaves(config)}
    for item in assignments:
        if "=" not in item:
            raise MgmmError(f"setting {item!r}: expected NAME=VALUE, e.g. search.batch=128")
        name, text = (s.strip() for s in item.split("=", 1))
        if name not in known:
            raise MgmmError(f"setting {name!r}: unknown for {type(config).__name__}; known: "
                            f"{', '.join(known)}")
        config = _replace(config, name.split("."), _parse(name, text, known[name]), name)
    return config


def _replace(config, path: list[str], value, name: str):
    """`config` with the field at `path` set to `value`; a value the config (or a nested one)
    refuses in its checks (`__post_init__`) is an MgmmError naming the whole dotted `name`."""
    head, *rest = path
    if rest:
        value = _replace(getattr(config, head), rest, value, name)
    try:
        return dataclasses.replace(config, **{head: value})
    except (TypeError, ValueError) as exc:  # MgmmError included (a ValueError)
        raise MgmmError(f"setting {name}={value!r}: {exc}") from None

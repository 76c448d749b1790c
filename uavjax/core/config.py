"""Config trees: nested ``flax.struct`` dataclasses with validated fields.

Every subsystem declares its parameters as a struct dataclass whose fields are
made with :func:`param`. A field is either *per-world* (a pytree leaf: a sweep
may vary it, it is batched to shape ``(W,)``) or *static* (``static=True``:
part of the tree structure, hashable, changes shapes or compiled code).

``from_dict`` turns a nested mapping (a parsed TOML table) into such a tree,
raising :class:`ConfigError` naming the dotted path of any unknown key, bad
type, non-finite number or out-of-range value.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


class ConfigError(ValueError):
    """A config value is invalid; the message names its dotted path."""


def param(
    default: Any,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    choices: Sequence[Any] | None = None,
    static: bool = False,
    doc: str = "",
):
    """A validated config field.

    Args:
      default: default value (a float, int, bool, str, tuple, or a nested
        config instance; nested configs are given as ``default_factory``).
      lo, hi: inclusive bounds (``lo_open`` makes the lower bound exclusive).
      choices: allowed values (for str modes).
      static: compile-time field (not a pytree leaf, cannot be swept).
      doc: one-line description with the unit.
    """
    meta = dict(lo=lo, hi=hi, lo_open=lo_open, choices=choices, static=static, doc=doc)
    if dataclasses.is_dataclass(default):
        return struct.field(pytree_node=True, default_factory=lambda: default, metadata=dict(meta, nested=True))
    return struct.field(pytree_node=not static, default=default, metadata=meta)


def _fields(cls):
    return {f.name: f for f in dataclasses.fields(cls)}


def _check_value(path: str, f: dataclasses.Field, value: Any) -> Any:
    meta = f.metadata
    default = f.default
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true/false, got {value!r}")
        return value
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        if meta.get("choices") and value not in meta["choices"]:
            raise ConfigError(f"{path}: {value!r} is not one of {list(meta['choices'])}")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)) or len(value) != len(default):
            raise ConfigError(f"{path}: expected a list of {len(default)} numbers, got {value!r}")
        out = tuple(_check_number(f"{path}[{i}]", meta, v, type(default[i])) for i, v in enumerate(value))
        return out
    if isinstance(default, (int, float)):
        return _check_number(path, meta, value, type(default))
    raise ConfigError(f"{path}: unsupported field type {type(default).__name__}")


def _check_number(path: str, meta: Mapping, value: Any, kind: type) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigError(f"{path}: expected a number, got {value!r}")
    if kind is int and float(value) != int(value):
        raise ConfigError(f"{path}: expected an integer, got {value!r}")
    if not math.isfinite(float(value)):
        raise ConfigError(f"{path}: must be finite, got {value!r}")
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and (value <= lo if meta.get("lo_open") else value < lo):
        op = ">" if meta.get("lo_open") else ">="
        raise ConfigError(f"{path}: must be {op} {lo}, got {value!r}")
    if hi is not None and value > hi:
        raise ConfigError(f"{path}: must be <= {hi}, got {value!r}")
    return int(value) if kind is int else float(value)


def from_dict(cls, data: Mapping[str, Any] | None, path: str = ""):
    """Build config ``cls`` from a nested mapping, validating every value.

    Missing keys take their defaults; unknown keys raise.
    """
    data = {} if data is None else data
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path or '<root>'}: expected a table, got {data!r}")
    fields = _fields(cls)
    for key in data:
        if key not in fields:
            where = f"{path}.{key}" if path else key
            raise ConfigError(f"{where}: unknown key (known: {', '.join(sorted(fields))})")
    kwargs = {}
    for name, f in fields.items():
        sub = f"{path}.{name}" if path else name
        if f.metadata.get("nested"):
            nested_cls = type(f.default_factory())
            kwargs[name] = from_dict(nested_cls, data.get(name), sub)
        elif name in data:
            kwargs[name] = _check_value(sub, f, data[name])
    obj = cls(**kwargs)
    check = getattr(obj, "check", None)
    if check is not None:
        check(path)
    return obj


def field_at(cls, dotted: str) -> dataclasses.Field:
    """The field object at ``dotted`` path below config class ``cls``."""
    parts = dotted.split(".")
    for i, name in enumerate(parts):
        fields = _fields(cls)
        if name not in fields:
            raise ConfigError(f"{'.'.join(parts[: i + 1])}: unknown key")
        f = fields[name]
        if i == len(parts) - 1:
            return f
        if not f.metadata.get("nested"):
            raise ConfigError(f"{'.'.join(parts[: i + 1])}: is a value, not a table")
        cls = type(f.default_factory())
    raise ConfigError(f"{dotted}: empty path")


def to_dict(obj) -> dict[str, Any]:
    """Nested plain-Python dict of a config tree (numbers as Python floats)."""
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = to_dict(v)
        elif isinstance(v, (jax.Array, np.ndarray)):
            out[f.name] = np.asarray(v).tolist()
        else:
            out[f.name] = v
    return out


def stack(configs: Sequence[Any]):
    """Stack per-world config trees into one tree with leaves of shape ``(W,)``.

    All configs must share their static fields (tree structure).
    """
    treedefs = {jax.tree_util.tree_structure(c) for c in configs}
    if len(treedefs) != 1:
        raise ConfigError("per-world configs differ in static (shape-changing) fields")
    return jax.tree_util.tree_map(lambda *xs: jnp.asarray(np.asarray(xs, dtype=np.float32)), *configs)


def broadcast(config, n_worlds: int):
    """One config tree repeated for ``n_worlds`` worlds, leaves ``(W,)`` float32."""
    return jax.tree_util.tree_map(lambda x: jnp.full((n_worlds,), x, dtype=jnp.float32), config)

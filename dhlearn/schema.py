"""One way to validate a config file: frozen dataclasses walked against plain (YAML/JSON) data.

Every config of dhlearn (the robot config, the training recipe, the policy metadata) is a frozen
dataclass. Its fields carry their type hint and, through :func:`spec`, their default and bounds,
each stated once; :func:`parse` walks loaded data into it and raises :class:`ConfigError`
naming the file and the field (``arm.yaml: joints[2].lower: lower (1.2) > upper (0.5)``).

What the walker checks, from the type hints alone: a mapping for each dataclass, no unknown
keys, required fields present, ``float`` finite (an int is accepted), ``int``/``bool``/``str``
exactly (``true`` is not a number), enums and ``Literal`` choices, ``X | None``, unions tried in
order, ``tuple[X, ...]`` and fixed ``tuple[X, Y, Z]``, ``dict[str, X]`` and nested dataclasses.
Bounds (``gt``/``ge``/``lt``/``le``, ``nonempty``) come from :func:`spec`; on a tuple they apply
to every entry. Whatever needs more than one field (``lower <= upper``, the joint count of
``home``) is a class's static ``_validate(values, ctx)`` hook, called with the converted values before
the instance is built; it may fill derived values in ``values``.

Why not pydantic: measured here, ``import pydantic`` alone takes 33-41 ms and building two small
models another ~100 ms, against 35 ms for the whole ``load_robot_config`` path before; this
walker is under 200 lines and keeps the errors' wording. Duplicate keys are refused by
:func:`dhlearn.config.read_yaml`, which sees the YAML nodes.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
import types
import typing
from typing import Any, Callable, Mapping

__all__ = ["ConfigError", "spec", "parse", "join_path"]


class ConfigError(ValueError):
    """A configuration file is wrong. The message names the file and the field."""

    def __init__(self, source: str, field_path: str, message: str) -> None:
        self.source = source
        self.field = field_path
        super().__init__(f"{source}: {field_path}: {message}")


def spec(default: Any = dataclasses.MISSING, *, default_factory: Any = dataclasses.MISSING,
         gt: float | None = None, ge: float | None = None, lt: float | None = None, le: float | None = None,
         nonempty: bool = False, derive: Callable[[dict[str, Any]], Any] | None = None,
         in_file: bool = True, hash: bool | None = None, doc: str = "") -> Any:
    """A dataclass field with its default and its bounds (``dataclasses.field`` plus metadata).

    Args:
        gt, ge, lt, le: bounds of a number (of every entry of a tuple of numbers).
        nonempty: a string or a sequence must not be empty.
        derive: when the file omits the field, its value is ``derive(values so far)`` (fields are
            converted in order); the dataclass itself then still requires it.
        in_file: False for a field set by the loader, never read from a file (``source``).
        hash: False leaves the field out of the instance's hash (a mapping, which has none).
        doc: what the field means, with its unit.
    """
    meta = {"gt": gt, "ge": ge, "lt": lt, "le": le, "nonempty": nonempty, "derive": derive,
            "in_file": in_file, "doc": doc}
    return dataclasses.field(default=default, default_factory=default_factory, hash=hash, metadata=meta)


def join_path(path: str, key: str | int) -> str:
    """``joints`` + 2 -> ``joints[2]``; ``tool`` + ``xyz`` -> ``tool.xyz``; ``""`` + ``name`` -> ``name``."""
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


def _what(tp: Any) -> str:
    names = {float: "a number", int: "an integer", bool: "true or false", str: "a string"}
    return names.get(tp, getattr(tp, "__name__", str(tp)))


@functools.lru_cache(maxsize=None)
def _fields(cls: type) -> tuple[tuple[dataclasses.Field, Any], ...]:
    """The file fields of a config class with their resolved type hints (resolved once)."""
    hints = typing.get_type_hints(cls)
    return tuple((f, hints[f.name]) for f in dataclasses.fields(cls) if f.init and f.metadata.get("in_file", True))


def _is_union(origin: Any) -> bool:
    return origin is typing.Union or origin is types.UnionType


class _Walker:
    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, path: str, message: str) -> ConfigError:
        return ConfigError(self.source, path or "<root>", message)

    def convert(self, tp: Any, v: Any, path: str) -> Any:
        origin, args = typing.get_origin(tp), typing.get_args(tp)
        if tp is Any:
            return v
        if dataclasses.is_dataclass(tp):
            return self.dataclass(tp, {} if v is None else v, path)
        if _is_union(origin):
            if v is None and type(None) in args:
                return None
            members = [a for a in args if a is not type(None)]
            errors = []
            for a in members:
                try:
                    return self.convert(a, v, path)
                except ConfigError as e:
                    errors.append(e)
            if len(members) == 1:
                raise errors[0]
            raise self.fail(path, f"expected {' or '.join(_what(a) for a in members)}, got {v!r}")
        if origin is typing.Literal:
            if v not in args or isinstance(v, bool) != any(isinstance(a, bool) for a in args):
                raise self.fail(path, f"unknown {path.rsplit('.', 1)[-1]} {v!r} (allowed: {', '.join(map(str, args))})")
            return v
        if isinstance(tp, type) and issubclass(tp, enum.Enum):
            try:
                return tp(v)
            except ValueError:
                allowed = ", ".join(str(c.value) for c in tp)
                raise self.fail(path, f"unknown {path.rsplit('.', 1)[-1]} {v!r} (allowed: {allowed})") from None
        if origin is tuple:
            if not isinstance(v, (list, tuple)):
                raise self.fail(path, f"expected a list, got {v!r}")
            if len(args) == 2 and args[1] is Ellipsis:
                return tuple(self.convert(args[0], x, join_path(path, k)) for k, x in enumerate(v))
            if len(v) != len(args):
                raise self.fail(path, f"expected a list of {len(args)} {'numbers' if args[0] is float else 'values'}, got {v!r}")
            return tuple(self.convert(a, x, join_path(path, k)) for k, (a, x) in enumerate(zip(args, v)))
        if origin is dict:
            if not isinstance(v, Mapping):
                raise self.fail(path, f"expected a mapping, got {type(v).__name__}")
            return {k: self.convert(args[1], x, join_path(path, str(k))) for k, x in v.items()}
        if tp is float:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise self.fail(path, f"expected a number, got {v!r}")
            if not math.isfinite(v):
                raise self.fail(path, f"must be finite, got {v!r}")
            return float(v)
        if tp in (int, bool, str):
            if not isinstance(v, tp) or (tp is int and isinstance(v, bool)):
                raise self.fail(path, f"expected {_what(tp)}, got {v!r}")
            return v
        raise TypeError(f"dhlearn.schema cannot walk the type {tp!r} (at {path})")  # a bug in a config class

    def bounds(self, meta: Mapping[str, Any], v: Any, path: str) -> None:
        if meta.get("nonempty") and v is not None and len(v) == 0:
            raise self.fail(path, "must not be empty" if isinstance(v, str) else "expected a non-empty list")
        checks = [(k, meta.get(k)) for k in ("gt", "ge", "lt", "le") if meta.get(k) is not None]
        if not checks or v is None:
            return
        ops = {"gt": (">", float.__gt__), "ge": (">=", float.__ge__), "lt": ("<", float.__lt__), "le": ("<=", float.__le__)}
        entries = list(enumerate(v)) if isinstance(v, tuple) else [(None, v)]
        for k, x in entries:
            if not isinstance(x, (int, float)) or isinstance(x, bool):
                continue
            for name, bound in checks:
                sym, op = ops[name]
                if not op(float(x), float(bound)):
                    which = "" if k is None else f"entry {k} "
                    raise self.fail(path, f"{which}must be {sym} {bound:g}, got {x}")

    def dataclass(self, cls: Any, data: Any, path: str) -> Any:
        if not isinstance(data, Mapping):
            raise self.fail(path, f"expected a mapping, got {type(data).__name__}")
        fields = _fields(cls)
        allowed = sorted(f.name for f, _ in fields)
        for key in data:
            if key not in allowed:
                raise self.fail(join_path(path, str(key)), f"unknown field (allowed: {', '.join(allowed)})")
        values: dict[str, Any] = {}
        for f, hint in fields:
            where = join_path(path, f.name)
            if f.name in data:
                values[f.name] = self.convert(hint, data[f.name], where)
                self.bounds(f.metadata, values[f.name], where)
            elif f.metadata.get("derive") is not None:
                values[f.name] = f.metadata["derive"](values)
            elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise self.fail(where, "missing required field")
        hook = getattr(cls, "_validate", None)
        if hook is not None:
            hook(values, _Context(self, path))
        if "source" in {f.name for f in dataclasses.fields(cls)} and not path:
            values["source"] = self.source
        return cls(**values)


class _Context:
    """What a ``_validate(values, ctx)`` hook gets: ``ctx.fail(field, message)`` raises the
    ConfigError at that field (relative to the class's own path); ``ctx.parse(cls, data, field)``
    walks a sub-section whose type the hook chose (e.g. by the algorithm)."""

    def __init__(self, walker: _Walker, path: str) -> None:
        self._walker, self._path = walker, path

    def where(self, field_path: str) -> str:
        return (f"{self._path}.{field_path}" if self._path else field_path) if field_path else self._path

    def fail(self, field_path: str, message: str) -> typing.NoReturn:
        raise self._walker.fail(self.where(field_path), message)

    def parse(self, cls: type, data: Any, field_path: str) -> Any:
        return self._walker.dataclass(cls, {} if data is None else data, self.where(field_path))


def parse(cls: type, data: Any, source: str = "<memory>") -> Any:
    """Validate plain data (as loaded from YAML or JSON) into the dataclass ``cls``.

    Raises:
        ConfigError: naming ``source`` and the field.
    """
    return _Walker(source).dataclass(cls, data, "")

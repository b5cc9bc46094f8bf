"""msgpack codec for bus messages: typed dataclasses in, bytes out, and back.

Every payload is an envelope `{"schema": SCHEMA_VERSION, "type": <registered name>, "body": ...}`
so a receiver can refuse what it cannot read. numpy arrays travel as a msgpack extension
(dtype, shape, raw bytes): camera frames and maps cross the bus without copies into lists.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, TypeVar

import msgpack
import numpy as np

SCHEMA_VERSION = 1
_NDARRAY_EXT = 1
_REGISTRY: dict[str, type] = {}
T = TypeVar("T")


class CodecError(ValueError):
    """A payload that is not a valid htnlift message."""


def bus_message(cls: type[T]) -> type[T]:
    """Register a dataclass as a bus message type (its class name is its wire name)."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls.__name__} must be a dataclass")
    if cls.__name__ in _REGISTRY and _REGISTRY[cls.__name__] is not cls:
        raise TypeError(f"bus message name {cls.__name__} registered twice")
    _REGISTRY[cls.__name__] = cls
    return cls


def registered_messages() -> dict[str, type]:
    return dict(_REGISTRY)


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        if arr.dtype.hasobject:
            raise CodecError("object arrays cannot be encoded")
        return msgpack.ExtType(_NDARRAY_EXT, msgpack.packb([arr.dtype.str, list(arr.shape), arr.tobytes()]))
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _ext_hook(code: int, data: bytes) -> Any:
    if code == _NDARRAY_EXT:
        dtype, shape, raw = msgpack.unpackb(data)
        return np.frombuffer(raw, dtype=np.dtype(dtype)).reshape(shape)
    return msgpack.ExtType(code, data)


def _to_wire(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _to_wire(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [_to_wire(v) for v in value]
    if isinstance(value, dict):
        return {k: _to_wire(v) for k, v in value.items()}
    return value


def _from_wire(value: Any, typ: Any, where: str) -> Any:
    origin = typing.get_origin(typ)
    if typ is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(typ)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _from_wire(value, inner[0], where)
    if isinstance(typ, type) and dataclasses.is_dataclass(typ):
        if not isinstance(value, dict):
            raise CodecError(f"{where}: expected a map for {typ.__name__}")
        hints = typing.get_type_hints(typ)
        kwargs = {}
        for f in dataclasses.fields(typ):
            if f.name in value:
                kwargs[f.name] = _from_wire(value[f.name], hints[f.name], f"{where}.{f.name}")
            elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise CodecError(f"{where}: missing field {f.name!r}")
        return typ(**kwargs)
    if origin is list:
        (item,) = typing.get_args(typ)
        return [_from_wire(v, item, f"{where}[]") for v in value]
    if origin is tuple:
        return tuple(value)
    if origin is dict:
        kt, vt = typing.get_args(typ)
        return {_from_wire(k, kt, where): _from_wire(v, vt, f"{where}[{k!r}]") for k, v in value.items()}
    if typ is np.ndarray:
        if not isinstance(value, np.ndarray):
            raise CodecError(f"{where}: expected an array")
        return value
    if typ is float and isinstance(value, int):
        return float(value)
    return value


def encode(msg: Any) -> bytes:
    name = type(msg).__name__
    if _REGISTRY.get(name) is not type(msg):
        raise CodecError(f"{name} is not a registered bus message")
    envelope = {"schema": SCHEMA_VERSION, "type": name, "body": _to_wire(msg)}
    return msgpack.packb(envelope, default=_default, use_bin_type=True)


def decode(payload: bytes, expect: type[T] | None = None) -> T:
    try:
        envelope = msgpack.unpackb(payload, ext_hook=_ext_hook, raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several unrelated types
        raise CodecError(f"not a msgpack payload: {exc}") from None
    if not isinstance(envelope, dict) or not {"schema", "type", "body"} <= envelope.keys():
        raise CodecError("payload is not an htnlift envelope")
    if envelope["schema"] != SCHEMA_VERSION:
        raise CodecError(f"schema version {envelope['schema']} not supported (this build reads {SCHEMA_VERSION})")
    cls = _REGISTRY.get(envelope["type"])
    if cls is None:
        raise CodecError(f"unknown message type {envelope['type']!r}")
    if expect is not None and cls is not expect:
        raise CodecError(f"expected {expect.__name__}, got {cls.__name__}")
    return _from_wire(envelope["body"], cls, cls.__name__)

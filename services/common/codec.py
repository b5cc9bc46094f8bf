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
MAX_PAYLOAD_BYTES = 64 * 1024 * 1024  # a camera frame is ~1.5 MB, a full map snapshot ~12 MB
MAX_ARRAY_DIMS = 4
_ARRAY_KINDS = "biuf"  # bool, signed, unsigned, float: never objects, strings or structured records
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
    if code != _NDARRAY_EXT:
        raise CodecError(f"unknown extension type {code}")
    parts = msgpack.unpackb(data, raw=False)
    if not (isinstance(parts, list) and len(parts) == 3):
        raise CodecError("an array is [dtype, shape, bytes]")
    dtype, shape, raw = parts
    if not isinstance(dtype, str) or len(dtype) > 8 or not isinstance(raw, bytes):
        raise CodecError("an array's dtype or data is malformed")
    dt = np.dtype(dtype)  # a malformed name raises TypeError: reported by decode as not a payload
    if dt.kind not in _ARRAY_KINDS or dt.itemsize > 8 or dt.fields is not None or dt.subdtype is not None:
        raise CodecError(f"array dtype {dtype!r} is not allowed")
    if (
        not isinstance(shape, list)
        or len(shape) > MAX_ARRAY_DIMS
        or not all(isinstance(n, int) and not isinstance(n, bool) and 0 <= n <= MAX_PAYLOAD_BYTES for n in shape)
    ):
        raise CodecError(f"array shape {str(shape)[:60]} is not allowed")
    if int(np.prod(shape, dtype=np.int64)) * dt.itemsize != len(raw):  # checked before anything is sized by it
        raise CodecError(f"array of shape {shape} and dtype {dtype} does not match its {len(raw)} bytes")
    return np.frombuffer(raw, dtype=dt).reshape(shape)


def _to_wire(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _to_wire(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [_to_wire(v) for v in value]
    if isinstance(value, dict):
        return {k: _to_wire(v) for k, v in value.items()}
    return value


def _from_wire(value: Any, typ: Any, where: str) -> Any:
    """value as typ, checked: every field of a message has the type its dataclass declares."""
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
        names = {f.name for f in dataclasses.fields(typ)}
        unknown = [k for k in value if k not in names]
        if unknown:
            raise CodecError(f"{where}: unknown field(s) {str(unknown)[:80]}")
        kwargs = {}
        for f in dataclasses.fields(typ):
            if f.name in value:
                kwargs[f.name] = _from_wire(value[f.name], hints[f.name], f"{where}.{f.name}")
            elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise CodecError(f"{where}: missing field {f.name!r}")
        return typ(**kwargs)
    if origin is list:
        (item,) = typing.get_args(typ)
        if not isinstance(value, list):
            raise CodecError(f"{where}: expected a list")
        return [_from_wire(v, item, f"{where}[]") for v in value]
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise CodecError(f"{where}: expected a list")
        args = typing.get_args(typ)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_from_wire(v, args[0], f"{where}[]") for v in value)
        if args and len(args) != len(value):
            raise CodecError(f"{where}: expected {len(args)} items")
        return tuple(_from_wire(v, t, f"{where}[]") for v, t in zip(value, args)) if args else tuple(value)
    if origin is dict:
        if not isinstance(value, dict):
            raise CodecError(f"{where}: expected a map")
        kt, vt = typing.get_args(typ)
        return {_from_wire(k, kt, where): _from_wire(v, vt, f"{where}[{k!r:.40}]") for k, v in value.items()}
    if typ is np.ndarray:
        if not isinstance(value, np.ndarray):
            raise CodecError(f"{where}: expected an array")
        return value
    if typ is bool:
        if not isinstance(value, bool):
            raise CodecError(f"{where}: expected a boolean")
        return value
    if typ is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise CodecError(f"{where}: expected an integer")
        return value
    if typ is float:
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise CodecError(f"{where}: expected a number")
        return float(value)
    if typ is str:
        if not isinstance(value, str):
            raise CodecError(f"{where}: expected a string")
        return value
    if typ is bytes:
        if not isinstance(value, bytes):
            raise CodecError(f"{where}: expected bytes")
        return value
    raise CodecError(f"{where}: no decoder for {typ}")  # a message type this codec cannot check


def encode(msg: Any) -> bytes:
    name = type(msg).__name__
    if _REGISTRY.get(name) is not type(msg):
        raise CodecError(f"{name} is not a registered bus message")
    envelope = {"schema": SCHEMA_VERSION, "type": name, "body": _to_wire(msg)}
    return msgpack.packb(envelope, default=_default, use_bin_type=True)


def decode(payload: bytes, expect: type[T] | None = None) -> T:
    """The message in payload, every field of the declared type; CodecError for anything else."""
    if not isinstance(payload, (bytes, bytearray, memoryview)) or len(payload) > MAX_PAYLOAD_BYTES:
        raise CodecError(f"a payload is bytes of at most {MAX_PAYLOAD_BYTES}")
    try:
        envelope = msgpack.unpackb(payload, ext_hook=_ext_hook, raw=False, strict_map_key=False)
    except CodecError:
        raise
    except Exception as exc:  # msgpack raises several unrelated types
        raise CodecError(f"not a msgpack payload: {str(exc)[:200]}") from None
    if not isinstance(envelope, dict) or not {"schema", "type", "body"} <= envelope.keys():
        raise CodecError("payload is not an htnlift envelope")
    if not isinstance(envelope["type"], str):
        raise CodecError("payload is not an htnlift envelope")
    if envelope["schema"] != SCHEMA_VERSION:
        raise CodecError(f"schema version {envelope['schema']} not supported (this build reads {SCHEMA_VERSION})")
    cls = _REGISTRY.get(envelope["type"])
    if cls is None:
        raise CodecError(f"unknown message type {envelope['type']!r}")
    if expect is not None and cls is not expect:
        raise CodecError(f"expected {expect.__name__}, got {cls.__name__}")
    try:
        return _from_wire(envelope["body"], cls, cls.__name__)
    except CodecError:
        raise
    except (TypeError, ValueError, RecursionError) as exc:  # a dataclass that refuses its fields
        raise CodecError(f"{cls.__name__}: {str(exc)[:200]}") from None

"""msgpack codec for bus messages: typed dataclasses in, bytes out, and back.

Every payload is an envelope `{"schema": SCHEMA_VERSION, "type": <registered name>, "body": ...}`
so a receiver can refuse what it cannot read. numpy arrays travel as a msgpack extension
(dtype, shape, raw bytes): camera frames and maps cross the bus without copies into lists.
Schema 2 adds a second extension, the same array zstd-compressed (docs/robot.md measured the
choice): a receiver checks the compressed frame's declared size against the array's shape and
dtype before it decompresses anything, and decompresses no further than that size.
"""

from __future__ import annotations

import dataclasses
import functools
import threading
import types
import typing
from typing import Any, TypeVar

import msgpack
import numpy as np
import zstandard

from .logs import clip

SCHEMA_VERSION = 2  # what this build writes
SCHEMA_VERSIONS_READ = (1, 2)  # a robot of the previous release still reaches this stack
_NDARRAY_EXT = 1  # [dtype, shape, raw bytes]
_ZSTD_NDARRAY_EXT = 2  # [dtype, shape, one zstd frame of the raw bytes] (schema 2)
# [dtype, shape, one zstd frame of the bytes shuffled: every element's first byte, then every
# second byte, ...] (schema 2): a noisy depth's high bytes are few values and its low bytes
# noise, so apart they code 18% smaller (docs/robot.md); a smooth depth codes better unshuffled
_SHUFFLED_ZSTD_NDARRAY_EXT = 3
# zstd level 1: on camera frames of train episodes it came within 3% of level 3's size at half
# its time, and 40% smaller than lz4 (docs/robot.md, `htnlift bench robot`)
ZSTD_LEVEL = 1
COMPRESS_MIN_BYTES = 1024  # smaller arrays (a pose, a class list) gain nothing worth the call
# The largest array a message carries: a full map snapshot, (C+2) channels of 320 x 320 cells
# (12.2 MB for ALFRED's 117 classes; room for 160 channels); a camera frame's are 0.36 MB each.
MAX_ARRAY_BYTES = 16 * 1024 * 1024
MAX_ARRAYS_PER_MESSAGE = 2  # a camera frame: depth and instance ids
MAX_ENVELOPE_BYTES = 1024 * 1024  # everything but the arrays: names, poses, classes, a detail
# the largest legitimate payload; Zenoh's receive limit (bus.zenoh_config) is set from it
MAX_PAYLOAD_BYTES = MAX_ARRAYS_PER_MESSAGE * MAX_ARRAY_BYTES + MAX_ENVELOPE_BYTES
MAX_ARRAY_DIMS = 4
# The longest list or map a field may hold (CameraFrame.classes: vision refuses more than 4096).
# The decoder walks a payload's headers first (_scan), within a budget of objects computed from
# the message type's fields, and only then unpacks it under these limits: an 8 MiB body of empty
# maps is refused after reading the budget's headers, where it once became 138 MB of objects.
MAX_CONTAINER_LEN = 4096
MAX_OBJECTS = 1 << 16  # a budget's ceiling, whatever a type's fields say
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


def _objects(typ: Any, depth: int = 0) -> int:
    """The most msgpack objects a legitimate value of typ can hold (a list or map of at most
    MAX_CONTAINER_LEN entries; an array is one extension object)."""
    if depth > 8:
        return MAX_OBJECTS
    origin = typing.get_origin(typ)
    if origin in (typing.Union, types.UnionType):
        return max(_objects(a, depth + 1) for a in typing.get_args(typ))
    if isinstance(typ, type) and dataclasses.is_dataclass(typ):
        hints = typing.get_type_hints(typ)
        return 1 + sum(1 + _objects(hints[f.name], depth + 1) for f in dataclasses.fields(typ))
    if origin in (list, tuple):
        args = [a for a in typing.get_args(typ) if a is not Ellipsis] or [Any]
        return 1 + MAX_CONTAINER_LEN * max(_objects(a, depth + 1) for a in args)
    if origin is dict:
        kt, vt = typing.get_args(typ)
        return 1 + MAX_CONTAINER_LEN * (_objects(kt, depth + 1) + _objects(vt, depth + 1))
    return 1


@functools.cache
def _budget(cls: type | None, _registered: int) -> int:
    """The objects a payload of cls (None: of any registered type) may unpack into, the envelope
    included, capped at MAX_OBJECTS (_registered: the registry's size, so a type added later
    counts)."""
    types_ = [cls] if cls is not None else list(_REGISTRY.values())
    return min(MAX_OBJECTS, 8 + max((_objects(t) for t in types_), default=0))


def _default(obj: Any, compress: bool = True) -> Any:
    """A numpy value on the wire; an array only as decode accepts one (its size, dims and dtype)."""
    if isinstance(obj, np.ndarray):
        arr = obj  # tobytes() writes C order whatever the layout (ascontiguousarray made a 0-d array 1-d)
        dt = arr.dtype
        if dt.hasobject or dt.kind not in _ARRAY_KINDS or dt.itemsize > 8 or dt.fields is not None:
            raise CodecError(f"an array of dtype {dt} cannot be sent (receivers refuse it)")
        if arr.ndim > MAX_ARRAY_DIMS or arr.nbytes > MAX_ARRAY_BYTES:
            raise CodecError(
                f"an array of shape {arr.shape} ({arr.nbytes} bytes) cannot be sent: receivers take at most "
                f"{MAX_ARRAY_DIMS} dimensions and {MAX_ARRAY_BYTES} bytes"
            )
        raw = arr.tobytes()
        code, body = _NDARRAY_EXT, raw
        if compress and len(raw) >= COMPRESS_MIN_BYTES:
            for way, data in ((_ZSTD_NDARRAY_EXT, raw), (_SHUFFLED_ZSTD_NDARRAY_EXT, _shuffle(raw, dt.itemsize))):
                if data is None:
                    continue
                packed = _compressor().compress(data)
                if len(packed) < len(body):  # the smallest of the three
                    code, body = way, packed
        return msgpack.ExtType(code, msgpack.packb([dt.str, list(arr.shape), body]))
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _shuffle(raw: bytes, itemsize: int) -> bytes | None:
    """Each element's k-th byte together, k = 0, 1, ...; None for one-byte elements (no change)."""
    if itemsize == 1:
        return None
    return np.frombuffer(raw, dtype=np.uint8).reshape(-1, itemsize).T.tobytes()


def _unshuffle(data: bytes, itemsize: int) -> bytes:
    return np.frombuffer(data, dtype=np.uint8).reshape(itemsize, -1).T.tobytes()


_local = threading.local()


def _compressor() -> zstandard.ZstdCompressor:
    """This thread's compressor: a ZstdCompressor is not safe to share between threads (gRPC
    handlers and bus callbacks encode at once). It writes the content size, which decode requires."""
    comp = getattr(_local, "compressor", None)
    if comp is None:
        comp = _local.compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
    return comp


def _decompressor() -> zstandard.ZstdDecompressor:
    # one per call: a ZstdDecompressor is not safe to share between threads. Its window, the
    # memory a frame may ask for, is bounded by the largest array.
    return zstandard.ZstdDecompressor(max_window_size=MAX_ARRAY_BYTES)


def _unzstd(packed: bytes, size: int) -> bytes:
    """The one zstd frame in packed, which must declare exactly `size` bytes of content."""
    try:
        declared = zstandard.frame_content_size(packed)
    except zstandard.ZstdError:
        raise CodecError("a compressed array is not a zstd frame") from None
    if declared != size:  # -1: a frame that does not say its size, refused before it is read
        raise CodecError(f"a compressed array declares {declared} bytes, its shape and dtype make {size}")
    reader = _decompressor().decompressobj()
    try:
        raw = reader.decompress(packed)  # libzstd stops at the declared size: no more is written
    except zstandard.ZstdError as exc:
        raise CodecError(f"a compressed array is corrupt: {clip(exc, 80)}") from None
    if len(raw) != size or not reader.eof or reader.unused_data:
        raise CodecError("a compressed array is not exactly one whole zstd frame")
    return raw


def _ext_hook(code: int, data: bytes) -> Any:
    if code not in (_NDARRAY_EXT, _ZSTD_NDARRAY_EXT, _SHUFFLED_ZSTD_NDARRAY_EXT):
        raise CodecError(f"unknown extension type {code}")
    if len(data) > MAX_ARRAY_BYTES + 256:
        raise CodecError(f"an array of more than {MAX_ARRAY_BYTES} bytes")
    # [dtype, shape, bytes]: the list, dtype, shape, its dims and the bytes (4 + MAX_ARRAY_DIMS
    # objects), no maps, no nested extensions
    _scan(data, 4 + MAX_ARRAY_DIMS)
    try:
        parts = msgpack.unpackb(
            data,
            raw=False,
            max_str_len=16,
            max_bin_len=len(data),
            max_array_len=max(3, MAX_ARRAY_DIMS),
            max_map_len=0,
            max_ext_len=0,
        )
    except CodecError:
        raise
    except Exception as exc:  # msgpack raises several unrelated types
        raise CodecError(f"an array is malformed: {str(exc)[:100]}") from None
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
    size = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
    if size > MAX_ARRAY_BYTES:
        raise CodecError(f"an array of shape {shape} and dtype {dtype} is more than {MAX_ARRAY_BYTES} bytes")
    if code == _ZSTD_NDARRAY_EXT:
        raw = _unzstd(raw, size)
    elif code == _SHUFFLED_ZSTD_NDARRAY_EXT:
        if dt.itemsize == 1:  # no writer shuffles single bytes
            raise CodecError("a shuffled array of one-byte elements")
        raw = _unshuffle(_unzstd(raw, size), dt.itemsize)
    elif size != len(raw):  # checked before anything is sized by it
        raise CodecError(f"array of shape {shape} and dtype {dtype} does not match its {len(raw)} bytes")
    return np.frombuffer(raw, dtype=dt).reshape(shape)


# msgpack's formats by first byte, for _scan: (length bytes of a str/bin/ext's size, fixed size
# after the header) and (bytes of an array's or map's count)
_SIZED = {0xC4: 1, 0xC5: 2, 0xC6: 4, 0xD9: 1, 0xDA: 2, 0xDB: 4, 0xC7: 1, 0xC8: 2, 0xC9: 4}
_FIXED = {0xC0: 0, 0xC2: 0, 0xC3: 0, 0xCA: 4, 0xCB: 8, 0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8}
_FIXED.update({0xD0: 1, 0xD1: 2, 0xD2: 4, 0xD3: 8, 0xD4: 2, 0xD5: 3, 0xD6: 5, 0xD7: 9, 0xD8: 17})
_COUNTED = {0xDC: (2, 1), 0xDD: (4, 1), 0xDE: (2, 2), 0xDF: (4, 2)}


def _scan(data: bytes | bytearray | memoryview, budget: int) -> None:
    """Walk the payload's headers without building anything: CodecError unless it is one msgpack
    value of at most `budget` objects, no list or map longer than MAX_CONTAINER_LEN. It reads at
    most `budget` headers, so a hostile payload costs no more than an honest one of its type."""
    pending, pos, size = 1, 0, len(data)
    while pending:
        if pos >= size:
            raise CodecError("the payload is truncated")
        budget -= 1
        if budget < 0:
            raise CodecError("the payload holds more objects than any message of its type")
        pending -= 1
        b = data[pos]
        pos += 1
        count = 0
        if b <= 0x7F or b >= 0xE0:
            continue
        if b <= 0x8F:
            count = 2 * (b & 0x0F)  # a map: a key and a value per entry
        elif b <= 0x9F:
            count = b & 0x0F
        elif b <= 0xBF:
            pos += b & 0x1F
        elif b in _FIXED:
            pos += _FIXED[b]
        elif b in _SIZED:
            width = _SIZED[b]
            pos += width + int.from_bytes(data[pos : pos + width], "big") + (1 if b >= 0xC7 and b <= 0xC9 else 0)
        elif b in _COUNTED:
            width, per = _COUNTED[b]
            count = per * int.from_bytes(data[pos : pos + width], "big")
            pos += width
        else:
            raise CodecError(f"byte 0x{b:02x} at {pos - 1} is no msgpack value")
        if count > (2 * MAX_CONTAINER_LEN if b in (0xDE, 0xDF) or 0x80 <= b <= 0x8F else MAX_CONTAINER_LEN):
            raise CodecError(f"a list or map of more than {MAX_CONTAINER_LEN} entries")
        pending += count
    if pos > size:
        raise CodecError("the payload is truncated")
    if pos != size:
        raise CodecError(f"{size - pos} bytes follow the message")


def _to_wire(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _to_wire(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple, dict)) and len(value) > MAX_CONTAINER_LEN:
        raise CodecError(
            f"a list or map of more than {MAX_CONTAINER_LEN} entries ({len(value)}) cannot be sent: receivers refuse it"
        )
    if isinstance(value, (str, bytes)) and len(value) > MAX_ENVELOPE_BYTES:  # decode's string and bytes limit
        raise CodecError(f"a string or bytes of more than {MAX_ENVELOPE_BYTES} ({len(value)}) cannot be sent")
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


def encode(msg: Any, schema: int = SCHEMA_VERSION) -> bytes:
    """msg as a payload of `schema` (1: arrays raw, as the previous release wrote and reads)."""
    name = type(msg).__name__
    if _REGISTRY.get(name) is not type(msg):
        raise CodecError(f"{name} is not a registered bus message")
    if schema not in SCHEMA_VERSIONS_READ:
        raise CodecError(f"schema {schema} cannot be written (this build writes {SCHEMA_VERSIONS_READ})")
    envelope = {"schema": schema, "type": name, "body": _to_wire(msg)}
    default = _default if schema >= 2 else functools.partial(_default, compress=False)
    payload = msgpack.packb(envelope, default=default, use_bin_type=True)
    # what every receiver's decode would refuse is refused here, where the sender learns of it
    # (a lossless publisher would otherwise send it, and every receiver drop it silently)
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise CodecError(f"a {name} of {len(payload)} bytes cannot be sent: receivers take {MAX_PAYLOAD_BYTES}")
    _scan(payload, _budget(_REGISTRY[name], len(_REGISTRY)))
    return payload


def _unpack(payload: bytes | bytearray | memoryview, cls: type | None) -> Any:
    """The payload unpacked under limits set, before anything is built, from its size and the
    schema of cls (None: the largest of every registered type)."""
    size = len(payload)
    _scan(payload, _budget(cls, len(_REGISTRY)))  # nothing is built unless this passes
    # unpackb reads the payload in place (an Unpacker would copy it whole into its buffer first)
    try:
        value = msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=False,
            ext_hook=_ext_hook,
            max_str_len=min(size, MAX_ENVELOPE_BYTES),
            max_bin_len=min(size, MAX_ENVELOPE_BYTES),
            max_array_len=MAX_CONTAINER_LEN,
            max_map_len=MAX_CONTAINER_LEN,
            max_ext_len=min(size, MAX_ARRAY_BYTES + 256),
        )
    except msgpack.ExtraData as exc:
        raise CodecError(f"{len(exc.extra)} bytes follow the message") from None
    return value


def decode(payload: bytes, expect: type[T] | None = None) -> T:
    """The message in payload, every field of the declared type; CodecError for anything else."""
    if not isinstance(payload, (bytes, bytearray, memoryview)) or len(payload) > MAX_PAYLOAD_BYTES:
        raise CodecError(f"a payload is bytes of at most {MAX_PAYLOAD_BYTES}")
    try:
        envelope = _unpack(payload, expect if expect in _REGISTRY.values() else None)
    except CodecError:
        raise
    except Exception as exc:  # msgpack raises several unrelated types
        raise CodecError(f"not a msgpack payload: {clip(exc, 200)}") from None
    if not isinstance(envelope, dict) or not {"schema", "type", "body"} <= envelope.keys() or len(envelope) != 3:
        raise CodecError("payload is not an htnlift envelope")
    if not isinstance(envelope["type"], str):
        raise CodecError("payload is not an htnlift envelope")
    schema = envelope["schema"]
    if type(schema) is not int or schema not in SCHEMA_VERSIONS_READ:  # an int: not true, not 1.0
        raise CodecError(
            f"schema version {clip(repr(schema), 40)} not supported (this build reads "
            f"{', '.join(map(str, SCHEMA_VERSIONS_READ))})"
        )
    cls = _REGISTRY.get(envelope["type"])
    if cls is None:
        raise CodecError(f"unknown message type {clip(repr(envelope['type']), 60)}")
    if expect is not None and cls is not expect:
        raise CodecError(f"expected {expect.__name__}, got {cls.__name__}")
    try:
        return _from_wire(envelope["body"], cls, cls.__name__)
    except CodecError:
        raise
    except (TypeError, ValueError, RecursionError) as exc:  # a dataclass that refuses its fields
        raise CodecError(f"{cls.__name__}: {clip(exc, 200)}") from None

"""Codec round trips of every bus message type, and refusal of what is not a message."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from htnlift.common import codec
from htnlift.common.messages import AgentPose, CameraFrame, DomainVersionAnnounced, EpisodeEvent, MapSnapshot

POSE = AgentPose(x=1.25, y=0.9, z=-2.5, rotation=90.0, horizon=30.0)
SAMPLES = {
    "AgentPose": POSE,
    "CameraFrame": CameraFrame(
        robot="r1",
        episode_id="e1",
        step=7,
        pose=POSE,
        depth=np.random.default_rng(0).random((300, 300), dtype=np.float32),
        instance_ids=np.arange(300 * 300, dtype=np.int32).reshape(300, 300) % 17,
        classes={1: "Apple", 16: "CounterTop"},
        stamp=12.5,
    ),
    "MapSnapshot": MapSnapshot(
        robot="r1",
        episode_id="e1",
        step=3,
        cell_m=0.05,
        origin_x=-6.0,
        origin_z=-6.0,
        channels=["Apple", "obstacle", "explored"],
        data=np.zeros((3, 240, 240), dtype=np.uint8),
    ),
    "DomainVersionAnnounced": DomainVersionAnnounced(
        version="v0003",
        directory="/d/v0003",
        manifest_sha256="ab" * 32,
        domains={"pick_and_place_simple": "pick_and_place_simple.hddl"},
    ),
    "EpisodeEvent": EpisodeEvent(robot="r1", episode_id="e1", stage="planning", detail="PLAN 12 steps", step=40),
}


def _equal(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    if hasattr(a, "__dataclass_fields__"):
        return type(a) is type(b) and all(_equal(getattr(a, f), getattr(b, f)) for f in a.__dataclass_fields__)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    return a == b and type(a) is type(b)


def test_every_registered_message_has_a_sample():
    assert set(codec.registered_messages()) == set(SAMPLES)


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_round_trip(name):
    msg = SAMPLES[name]
    back = codec.decode(codec.encode(msg))
    assert _equal(msg, back)
    assert codec.decode(codec.encode(msg), expect=type(msg)) is not None


def test_wrong_expected_type_is_refused():
    with pytest.raises(codec.CodecError, match="expected MapSnapshot"):
        codec.decode(codec.encode(SAMPLES["EpisodeEvent"]), expect=MapSnapshot)


def test_schema_version_travels_and_is_checked():
    raw = msgpack.unpackb(codec.encode(POSE))
    assert raw["schema"] == codec.SCHEMA_VERSION and raw["type"] == "AgentPose"
    raw["schema"] = codec.SCHEMA_VERSION + 1
    with pytest.raises(codec.CodecError, match="schema version"):
        codec.decode(msgpack.packb(raw))


@pytest.mark.parametrize("schema", [True, 1.0, "1", [1]])
def test_a_schema_version_that_only_equals_1_is_refused(schema, measured):
    raw = msgpack.unpackb(codec.encode(POSE))
    raw["schema"] = schema  # True == 1 and 1.0 == 1 in Python: once they passed as version 1
    with pytest.raises(codec.CodecError, match="schema version") as err:
        codec.decode(msgpack.packb(raw))
    measured(f"a bus message of schema version {schema!r}", f"CodecError: {err.value}")


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\xc1garbage",
        msgpack.packb([1, 2]),
        msgpack.packb({"schema": 1, "type": "Nope", "body": {}}),
        msgpack.packb({"schema": 1, "type": "AgentPose", "body": {"x": 1}}),
    ],
)
def test_garbage_is_refused(payload):
    with pytest.raises(codec.CodecError):
        codec.decode(payload)


def test_unregistered_type_cannot_be_encoded():
    with pytest.raises(codec.CodecError):
        codec.encode(object())


@settings(max_examples=60, deadline=None)
@given(
    hnp.arrays(
        dtype=st.sampled_from([np.uint8, np.int32, np.int64, np.float32, np.float64, np.bool_]),
        shape=hnp.array_shapes(min_dims=1, max_dims=codec.MAX_ARRAY_DIMS, max_side=8),
    )
)
def test_arrays_round_trip(arr):
    snap = MapSnapshot(robot="r", episode_id="e", step=0, cell_m=0.05, origin_x=0, origin_z=0, channels=[], data=arr)
    back = codec.decode(codec.encode(snap))
    assert back.data.dtype == arr.dtype and back.data.shape == arr.shape
    assert np.array_equal(back.data, arr, equal_nan=arr.dtype.kind == "f")


# Fuzzing: whatever bytes a bus peer sends, decode gives a message whose every field has its
# declared type, or a CodecError; never another exception, never an array bigger than its bytes.

WIRE = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats()
    | st.text(max_size=12)
    | st.binary(max_size=12),
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.dictionaries(st.text(max_size=6) | st.integers(-(2**63), 2**63 - 1), inner, max_size=4)
    ),
    max_leaves=12,
)


def _well_typed(value, typ) -> bool:
    import dataclasses
    import typing

    origin = typing.get_origin(typ)
    if dataclasses.is_dataclass(typ):
        hints = typing.get_type_hints(typ)
        return type(value) is typ and all(
            _well_typed(getattr(value, f.name), hints[f.name]) for f in dataclasses.fields(typ)
        )
    if origin is list:
        return isinstance(value, list) and all(_well_typed(v, typing.get_args(typ)[0]) for v in value)
    if origin is dict:
        kt, vt = typing.get_args(typ)
        return isinstance(value, dict) and all(_well_typed(k, kt) and _well_typed(v, vt) for k, v in value.items())
    if typ is np.ndarray:
        return isinstance(value, np.ndarray) and value.dtype.kind in "biuf"
    if typ is float:
        return type(value) is float
    if typ is int:
        return type(value) is int
    return type(value) is typ


def _decoded_or_refused(payload: bytes, name: str) -> None:
    try:
        msg = codec.decode(payload)
    except codec.CodecError:
        return
    assert _well_typed(msg, codec.registered_messages()[name]), msg


@settings(max_examples=400, deadline=None)
@given(name=st.sampled_from(sorted(SAMPLES)), data=st.data())
def test_fuzzed_bodies_decode_well_typed_or_are_refused(name, data):
    body = codec._to_wire(SAMPLES[name])
    for key in data.draw(st.lists(st.sampled_from(sorted(body)), max_size=3)):  # some fields replaced
        body[key] = data.draw(WIRE)
    if data.draw(st.booleans()):
        body[data.draw(st.text(max_size=6))] = data.draw(WIRE)  # an unknown field, perhaps
    if data.draw(st.integers(0, 9)) == 0:
        body = data.draw(WIRE)  # or no body at all
    payload = msgpack.packb({"schema": 1, "type": name, "body": body}, default=codec._default, use_bin_type=True)
    _decoded_or_refused(payload, name)


@settings(max_examples=300, deadline=None)
@given(
    dtype=st.sampled_from(["<f4", "<i4", "|u1", "|b1", "<f8", "|O", "<U8", "|V4", "<c16", "bogus", "<M8[s]"]),
    shape=st.lists(st.integers(min_value=-2, max_value=2**40), max_size=6),
    raw=st.binary(max_size=64),
)
def test_fuzzed_arrays_are_refused_unless_exactly_right(dtype, shape, raw):
    ext = msgpack.ExtType(1, msgpack.packb([dtype, shape, raw], use_bin_type=True))
    body = codec._to_wire(SAMPLES["MapSnapshot"])
    body["data"] = ext
    _decoded_or_refused(
        msgpack.packb({"schema": 1, "type": "MapSnapshot", "body": body}, use_bin_type=True), "MapSnapshot"
    )


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_fuzzed_bytes_are_refused(payload):
    try:
        codec.decode(payload)
    except codec.CodecError:
        pass


# Bounded decoding (issue 37, finding 2): a payload's headers are walked within a budget of
# objects that the message type allows before anything is built, so a hostile body costs about
# what an honest one does. msgpack.unpackb on main built every object first: a 2 MB body of
# empty maps peaked at +138 MB.


def _peak_mib(fn) -> float:
    import tracemalloc

    tracemalloc.start()
    try:
        fn()
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return peak / 2**20


def _event_with_detail(detail) -> bytes:
    body = codec._to_wire(SAMPLES["EpisodeEvent"])
    body["detail"] = detail
    return msgpack.packb({"schema": 1, "type": "EpisodeEvent", "body": body}, use_bin_type=True)


@pytest.mark.parametrize(
    "hostile",
    [
        [{}] * 2_000_000,  # one list of two million empty maps (2 MB of payload)
        [[{}] * 4096] * 480,  # lists no longer than the cap, but more objects than any message holds
        {i: {} for i in range(1_000_000)},  # a map of a million entries
    ],
    ids=["long-list", "many-short-lists", "big-map"],
)
def test_a_body_of_empty_containers_is_refused_before_it_is_built(hostile, measured):
    payload = _event_with_detail(hostile)
    assert len(payload) > 1_500_000
    said = []

    def refuse():
        with pytest.raises(codec.CodecError, match="more than|more objects") as err:
            codec.decode(payload)
        said.append(str(err.value))

    peak = _peak_mib(refuse)
    measured(
        f"an EpisodeEvent whose detail is {len(payload) / 1e6:.1f} MB of empty containers "
        f"({'a list of 2,000,000' if isinstance(hostile, list) and len(hostile) > 4096 else 'lists of 4,096' if isinstance(hostile, list) else 'a map of 1,000,000'})",
        f"CodecError ({said[0]}), decoder's peak {peak * 1024:.0f} KiB (tracemalloc; main built it whole: over 100 MB)",
    )
    assert peak < 8  # the payload is a few MB; building it took over 100 MB


def test_a_huge_schema_or_type_value_is_clipped_in_the_refusal(measured):
    raw = msgpack.unpackb(codec.encode(POSE))
    longest = 0
    for field in ("schema", "type"):
        hostile = dict(raw, **{field: "x" * 500_000})
        with pytest.raises(codec.CodecError) as err:
            codec.decode(msgpack.packb(hostile))
        assert len(str(err.value)) < 400  # once the whole value: an 8 MiB message made an 8 MiB log line
        longest = max(longest, len(str(err.value)))
    measured(
        "a bus message whose schema or type is 500,000 characters",
        f"CodecError of at most {longest} characters (once the whole value, into the log)",
    )


def test_bytes_after_the_message_and_extra_envelope_keys_are_refused(measured):
    good = codec.encode(POSE)
    with pytest.raises(codec.CodecError, match="follow the message"):
        codec.decode(good + b"\x00")
    raw = msgpack.unpackb(good)
    with pytest.raises(codec.CodecError, match="envelope"):
        codec.decode(msgpack.packb(dict(raw, extra="x" * 1000)))
    measured("a message with a byte after it; an envelope with a fourth key", "CodecError, both")


def test_the_largest_honest_messages_still_decode(measured):
    classes = {i: "Apple" for i in range(codec.MAX_CONTAINER_LEN)}
    frame = SAMPLES["CameraFrame"]
    big = CameraFrame(**{**frame.__dict__, "classes": classes})
    assert codec.decode(codec.encode(big), CameraFrame).classes == classes
    channels = [f"C{i}" for i in range(160)]  # room beyond ALFRED's 117 classes + 2
    snap = MapSnapshot("r", "e", 1, 0.05, 0.0, 0.0, channels, np.zeros((160, 320, 320), dtype=np.uint8))
    payload = codec.encode(snap)
    assert len(payload) <= codec.MAX_PAYLOAD_BYTES
    assert codec.decode(payload, MapSnapshot).data.shape == (160, 320, 320)
    too_many = CameraFrame(**{**frame.__dict__, "classes": {i: "A" for i in range(codec.MAX_CONTAINER_LEN + 1)}})
    with pytest.raises(codec.CodecError, match="more than"):
        codec.decode(codec.encode(too_many))
    measured(
        f"the largest honest messages: a frame of {codec.MAX_CONTAINER_LEN} classes, a {len(payload) / 2**20:.1f} MiB "
        "map of 160 x 320 x 320 cells; one class more",
        "both decoded; one class more refused",
    )

"""Property-based tests (issue 37): what a bus peer, a PlanHDDL client or a Generate client may
send, drawn by hypothesis. Each input is either taken (a message of the declared types, a parsed
problem, a compiled constraint whose output stays in its language) or refused with the module's
own error (CodecError, Unsupported or ValueError, SchemaError or InstructionError); never another
exception, and a bus payload never costs more memory than a small multiple of its size.

Bounded and derandomized: every test draws a fixed sequence of examples (the same in CI as here)
and takes a few seconds."""

from __future__ import annotations

import dataclasses
import json
import math
import tracemalloc
import typing

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from htnlift.common import codec
from htnlift.common.config import load_config
from htnlift.common.contracts import InstructionError
from htnlift.common.pb import llm_pb2
from htnlift.llm.backends import MAX_SCHEMA_CHARS, constraint_of
from htnlift.llm.constrained import SchemaError, accepts, choices_node, decode
from htnlift.llm.engine import LanguageEngine
from htnlift.planner import hddl

from .test_codec import _well_typed
from .test_language import EOS, VOCAB


def bounded(examples: int, deadline_ms: int | None = 2000):
    """A test's hypothesis settings: a fixed number of examples drawn in a fixed order."""
    return settings(
        max_examples=examples,
        deadline=deadline_ms,
        derandomize=True,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )


# The bus codec -------------------------------------------------------------------------------
# Valid messages of every registered type, built from the dataclasses' own field types, so a
# message type added later is drawn too (or this raises, naming the type it cannot draw).

ARRAY_DTYPES = ["|u1", "|i1", "<i2", "<i4", "<i8", ">i4", "<u2", "<u4", "<u8", "<f4", "<f8", ">f8", "|b1"]


def _values(typ) -> st.SearchStrategy:
    origin = typing.get_origin(typ)
    if dataclasses.is_dataclass(typ):
        hints = typing.get_type_hints(typ)
        return st.builds(typ, **{f.name: _values(hints[f.name]) for f in dataclasses.fields(typ)})
    if origin is list:
        return st.lists(_values(typing.get_args(typ)[0]), max_size=6)
    if origin is dict:
        kt, vt = typing.get_args(typ)
        return st.dictionaries(_values(kt), _values(vt), max_size=6)
    if typ is np.ndarray:
        return hnp.arrays(
            dtype=st.sampled_from(ARRAY_DTYPES).map(np.dtype),
            shape=hnp.array_shapes(min_dims=0, max_dims=codec.MAX_ARRAY_DIMS, min_side=0, max_side=6),
        )
    if typ is str:
        return st.text(max_size=24)
    if typ is int:
        return st.integers(min_value=-(2**63), max_value=2**64 - 1)  # msgpack's whole range
    if typ is float:
        return st.floats(allow_nan=True, allow_infinity=True)
    if typ is bool:
        return st.booleans()
    raise AssertionError(f"no strategy for a bus message field of type {typ!r}")


MESSAGES = st.sampled_from(sorted(codec.registered_messages())).flatmap(
    lambda name: _values(codec.registered_messages()[name])
)


def _same(a, b) -> bool:
    """Equal, NaN equal to NaN, arrays equal in dtype, shape and bytes."""
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(_same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float):
        return type(b) is float and (a == b or math.isnan(a) and math.isnan(b))
    return type(a) is type(b) and a == b


def test_every_registered_message_type_can_be_drawn():
    for name, cls in codec.registered_messages().items():
        assert _values(cls) is not None, name


@bounded(300)
@given(MESSAGES)
def test_every_valid_message_round_trips(msg):
    payload = codec.encode(msg)
    assert _same(codec.decode(payload), msg)
    assert _same(codec.decode(payload, expect=type(msg)), msg)
    others = [c for c in codec.registered_messages().values() if c is not type(msg)]
    with pytest.raises(codec.CodecError):  # "expected ...", or more objects than that type holds
        codec.decode(payload, expect=others[0])


# A payload costs at most a few times its size plus what the objects its type may hold take (the
# decoder walks the headers within that type's object budget before it builds anything): a body
# of empty maps once cost 69 times its size, without bound. The services decode with `expect`,
# the budget of their one type; without it, the largest type's (at most codec.MAX_OBJECTS).
BYTES_PER_OBJECT = 256  # a Python object msgpack builds, with its share of a list or dict
MEMORY_SLACK = 256 * 1024  # msgpack's and numpy's own small allocations


def _memory_bound(payload: bytes, expect: type | None) -> int:
    objects = codec._budget(expect, len(codec.registered_messages()))
    return 4 * len(payload) + BYTES_PER_OBJECT * objects + MEMORY_SLACK


def _decoded_or_refused(payload: bytes, expect: type | None = None) -> object | None:
    """decode(payload, expect) as a message of well-typed fields, or None when it is refused;
    within _memory_bound either way."""
    tracemalloc.start()
    try:
        try:
            msg = codec.decode(payload, expect)
        except codec.CodecError as exc:
            msg = None
            assert len(str(exc)) < 400, "a refusal repeats the payload"
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak <= _memory_bound(payload, expect), f"{peak} bytes to decode {len(payload)}"
    if msg is not None:
        assert _well_typed(msg, type(msg)), msg
        assert expect is None or type(msg) is expect
    return msg


@bounded(400)
@given(st.binary(max_size=512))
def test_arbitrary_bytes_are_a_message_or_a_codec_error(payload):
    _decoded_or_refused(payload)


@bounded(300)
@given(msg=MESSAGES, data=st.data())
def test_damaged_encodings_are_a_message_or_a_codec_error(msg, data):
    payload = bytearray(codec.encode(msg))
    for _ in range(data.draw(st.integers(1, 4))):
        at = data.draw(st.integers(0, len(payload)))
        how = data.draw(st.sampled_from(["flip", "cut", "insert", "truncate"]))
        if how == "flip" and at < len(payload):
            payload[at] ^= data.draw(st.integers(1, 255))
        elif how == "cut":
            del payload[at : at + data.draw(st.integers(1, 16))]
        elif how == "insert":
            payload[at:at] = data.draw(st.binary(min_size=1, max_size=16))
        else:
            del payload[at:]
    _decoded_or_refused(bytes(payload))


# arbitrary msgpack values: scalars of every msgpack kind, extensions (the array one among them),
# and containers, some of them repeated many times over (the shape of a decompression bomb)
SCALARS = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats()
    | st.text(max_size=16)
    | st.binary(max_size=16)
    | st.builds(msgpack.ExtType, st.integers(0, 127), st.binary(max_size=24))
    | st.builds(
        lambda dt, shape, raw: msgpack.ExtType(1, msgpack.packb([dt, shape, raw])),
        st.sampled_from(ARRAY_DTYPES + ["|O", "<U4", "|V2", "<c8", "<M8[s]", "x"]),
        st.lists(st.integers(-1, 2**33), max_size=6),
        st.binary(max_size=32),
    )
)
STRUCTURES = st.recursive(
    SCALARS,
    lambda inner: (
        st.lists(inner, max_size=5)
        | st.dictionaries(st.text(max_size=8) | st.integers(-(2**63), 2**63 - 1), inner, max_size=5)
        | st.tuples(inner, st.integers(1, 3000)).map(lambda t: [t[0]] * t[1])  # repeated
        | st.integers(1, 3000).map(lambda n: {i: {} for i in range(n)})
    ),
    max_leaves=10,
)
NAMES = st.sampled_from(sorted(codec.registered_messages()))


def _envelope(data) -> object:
    kind = data.draw(st.sampled_from(["right", "fields", "anything"]))
    if kind == "anything":
        return data.draw(STRUCTURES)
    name = data.draw(NAMES)
    if kind == "right":  # a right envelope around an arbitrary body
        return {"schema": 1, "type": name, "body": data.draw(STRUCTURES)}
    body = codec._to_wire(data.draw(_values(codec.registered_messages()[name])))  # some fields replaced
    for key in data.draw(st.lists(st.sampled_from(sorted(body)), max_size=3)):
        body[key] = data.draw(STRUCTURES)
    if data.draw(st.booleans()):
        body[data.draw(st.text(max_size=8))] = data.draw(STRUCTURES)
    envelope = {"schema": data.draw(st.sampled_from([1, 1, 1, 0, 2, True, 1.0, "1"])), "type": name, "body": body}
    if data.draw(st.integers(0, 5)) == 0:
        envelope[data.draw(st.text(max_size=4))] = data.draw(SCALARS)
    return envelope


@bounded(150, deadline_ms=None)
@given(st.data())
def test_arbitrary_msgpack_structures_are_a_message_or_a_codec_error(data):
    value = _envelope(data)
    try:
        payload = msgpack.packb(value, default=codec._default, use_bin_type=True)
    except (OverflowError, ValueError):  # not representable in msgpack: nothing a peer could send
        return
    _decoded_or_refused(payload)
    named = codec.registered_messages().get(value.get("type") if isinstance(value, dict) else None)
    _decoded_or_refused(payload, named or data.draw(st.sampled_from(list(codec.registered_messages().values()))))


# The HDDL reader the planner uses on a user's text (PlanHDDL: check_text, then
# unified-planning's reader, then the in-process backend's grounding and compilation) --------

DOMAIN = """(define (domain tidy)
  (:requirements :typing :hierarchy :negative-preconditions)
  (:types room thing - object)
  (:predicates (at ?t - thing ?r - room) (held ?t - thing) (free))
  (:task put :parameters (?t - thing ?r - room))
  (:method put-it :parameters (?t - thing ?from ?r - room)
    :task (put ?t ?r)
    :precondition (and (at ?t ?from) (free))
    :ordered-subtasks (and (take ?t ?from) (drop ?t ?r)))
  (:action take :parameters (?t - thing ?r - room)
    :precondition (and (at ?t ?r) (free)) :effect (and (held ?t) (not (at ?t ?r)) (not (free))))
  (:action drop :parameters (?t - thing ?r - room)
    :precondition (held ?t) :effect (and (at ?t ?r) (free) (not (held ?t)))))"""
PROBLEM = """(define (problem p1) (:domain tidy)
  (:objects kitchen hall - room apple - thing)
  (:htn :ordered-subtasks (and (put apple hall)))
  (:init (at apple kitchen) (free))
  (:goal (and (at apple hall))))"""
HDDL_PIECES = [
    "(",
    ")",
    " ",
    "\n",
    "?x",
    "-",
    ":",
    "and",
    "not",
    "forall",
    "(:method m :parameters () :task (put ?t ?r) :subtasks (and))",
    ":ordered-subtasks",
    ":subtasks",
    ":precondition",
    ":effect",
    ":parameters",
    "(define",
    "(domain",
    "object",
    "apple",
    "\x00",
    "é",
    ";",
    '"',
    "(" * 40,
]


@st.composite
def perturbed(draw, text: str) -> str:
    """text with a few spans cut, repeated or replaced by HDDL's own words and punctuation."""
    for _ in range(draw(st.integers(1, 4))):
        at = draw(st.integers(0, len(text)))
        end = min(len(text), at + draw(st.integers(0, 40)))
        how = draw(st.sampled_from(["cut", "insert", "repeat", "replace", "truncate"]))
        if how == "cut":
            text = text[:at] + text[end:]
        elif how == "insert":
            text = text[:at] + draw(st.sampled_from(HDDL_PIECES) | st.text(max_size=6)) + text[at:]
        elif how == "repeat":
            text = text[:end] + text[at:end] * draw(st.integers(1, 3)) + text[end:]
        elif how == "replace":
            text = text[:at] + draw(st.sampled_from(HDDL_PIECES)) + text[end:]
        else:
            text = text[:at]
    return text


TEXTS = st.one_of(
    st.tuples(perturbed(DOMAIN), st.just(PROBLEM)),
    st.tuples(st.just(DOMAIN), perturbed(PROBLEM)),
    st.tuples(perturbed(DOMAIN), perturbed(PROBLEM)),
    st.tuples(st.text(max_size=80), st.text(max_size=80)),
)


@pytest.fixture(scope="module")
def hddl_reader():
    """The reader once imported and warmed (unified-planning's first import takes seconds)."""
    up = hddl.read_up(DOMAIN, PROBLEM)
    assert [a.name for a in up.actions] == ["take", "drop"]
    return hddl.read_up


def _read(read_up, domain: str, problem: str) -> str:
    """What PlanHDDL makes of the texts before any search: 'refused' (empty or too big: a
    ValueError, INVALID_ARGUMENT), 'unsupported' (Unsupported, with the reader's reason: the
    answer UNSUPPORTED), or 'read' (read, compiled and grounded, ready for the search)."""
    from htnlift.planner.backends.inprocess import compile_domain

    try:
        hddl.check_text(domain, problem)
    except ValueError as exc:
        assert str(exc).startswith("the "), exc
        return "refused"
    assert isinstance(hddl.domain_name(domain), str)
    try:
        up = read_up(domain, problem)
        try:
            compile_domain(up)
        except ValueError as exc:
            raise hddl.Unsupported(str(exc)) from None
        hddl.ground_problem(up)
    except hddl.Unsupported as exc:
        assert str(exc).strip(), "an Unsupported without its reason"
        return "unsupported"
    return "read"


@bounded(80, deadline_ms=5000)
@given(TEXTS)
def test_perturbed_or_arbitrary_hddl_is_read_or_refused_clearly(hddl_reader, texts):
    outcome = _read(hddl_reader, *texts)
    event(outcome)  # --hypothesis-show-statistics: how many were read, how many refused
    assert outcome in ("refused", "unsupported", "read")


def test_the_unperturbed_texts_are_read(hddl_reader):
    assert _read(hddl_reader, DOMAIN, PROBLEM) == "read"


# The constrained decoder's inputs (Generate: json_schema, choices, stop strings, messages) -----

JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=10),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=10,
)
KEYWORDS = sorted(
    {"type", "enum", "const", "properties", "items", "minItems", "maxItems", "maxLength", "required"}
    | {"additionalProperties", "title", "description", "$schema", "anyOf", "pattern", "minimum", "$ref"}
)
TYPES = st.sampled_from(["object", "array", "string", "integer", "number", "boolean", "null", "tuple", ""])
SCHEMA_LIKE = st.recursive(
    st.fixed_dictionaries({"type": TYPES | JSON}, optional={"maxLength": JSON, "enum": JSON, "const": JSON}),
    lambda inner: (
        st.fixed_dictionaries(
            {"type": st.just("object")},
            optional={"properties": st.dictionaries(st.text(max_size=8), inner, max_size=4) | JSON},
        )
        | st.fixed_dictionaries(
            {"type": st.just("array")},
            optional={"items": inner | JSON, "minItems": JSON | st.integers(-2, 2000), "maxItems": JSON},
        )
        | st.dictionaries(st.sampled_from(KEYWORDS), inner | JSON, max_size=4)
    ),
    max_leaves=8,
)


def _schema_text(data) -> str:
    """A Generate's json_schema: JSON much like a schema, any JSON, or any text at all."""
    kind = data.draw(st.sampled_from(["schema", "schema", "json", "text", "deep"]))
    if kind == "text":
        return data.draw(st.text(max_size=60))
    if kind == "deep":  # nested past the compiler's depth, and past json's recursion
        depth = data.draw(st.integers(10, 3000))
        return '{"type":"array","items":' * depth + '{"type":"null"}' + "}" * depth
    return json.dumps(data.draw(SCHEMA_LIKE if kind == "schema" else JSON))


def _rng_logits(seed: int):
    rng = np.random.default_rng(seed)
    return rng, lambda ids: rng.normal(size=EOS + 1) * 4


@bounded(300)
@given(data=st.data(), seed=st.integers(0, 2**31))
def test_any_json_schema_is_refused_or_decodes_within_it(data, seed):
    text = _schema_text(data)
    req = llm_pb2.GenerateRequest(prompt="x", json_schema=text)
    try:
        node = constraint_of(req)
    except SchemaError as exc:
        event("refused")
        assert str(exc) and len(str(exc)) < 2 * MAX_SCHEMA_CHARS
        return
    event("compiled")
    if node is None:  # an empty json_schema: no constraint
        assert text == ""
        return
    rng, logits = _rng_logits(seed)
    out = decode(logits, VOCAB, EOS, node, max_tokens=data.draw(st.integers(1, 40)), temperature=1.0, rng=rng)
    assert accepts(node, out.text), (text, out.text)
    if "NaN" not in out.text and "Infinity" not in out.text:  # a const of NaN is Python's JSON, not JSON
        json.loads(out.text)


@bounded(300)
@given(choices=st.lists(st.text(max_size=12), max_size=8), seed=st.integers(0, 2**31), budget=st.integers(1, 30))
def test_any_choice_list_is_refused_or_decodes_to_one_of_them(choices, seed, budget):
    try:
        node = choices_node(choices)
    except SchemaError:
        assert not any(choices), choices  # refused only when no choice is a text
        return
    rng, logits = _rng_logits(seed)
    out = decode(logits, VOCAB, EOS, node, max_tokens=budget, temperature=1.0, rng=rng)
    assert out.text in choices and accepts(node, out.text)


@pytest.fixture(scope="module")
def engine():
    """The language engine's request checks, with no model behind them."""
    return LanguageEngine(load_config(None, env={}), backend=object())


@bounded(300)
@given(
    choices=st.lists(st.text(max_size=300), max_size=3) | st.integers(0, 400).map(lambda n: ["c"] * n),
    stop=st.lists(st.text(max_size=80), max_size=3) | st.integers(0, 40).map(lambda n: ["s"] * n),
    messages=st.lists(st.text(max_size=20), max_size=3) | st.integers(0, 100).map(lambda n: ["m"] * n),
    prompt=st.text(max_size=10),
    schema=st.sampled_from(["", '{"type":"boolean"}', "{", "[]"]),
)
def test_any_generate_request_is_refused_with_a_reason_or_passes_its_checks(
    engine, choices, stop, messages, prompt, schema
):
    cfg = engine.cfg
    req = llm_pb2.GenerateRequest(
        prompt=prompt,
        choices=choices,
        stop=stop,
        json_schema=schema,
        messages=[llm_pb2.ChatMessage(role="user", content=m) for m in messages],
    )
    within = (
        len(choices) <= cfg.max_choices
        and all(len(c) <= cfg.max_choice_chars for c in choices)
        and len(stop) <= cfg.max_stop
        and all(len(s) <= cfg.max_stop_chars for s in stop)
        and len(messages) <= cfg.max_messages
        and bool(prompt or messages)
    )
    try:
        engine.check_generate(req)
    except InstructionError as exc:
        assert not within and exc.code in ("empty", "too_long"), exc
        return
    assert within, req
    try:  # then the constraint: both kinds at once, bad JSON or empty choices are SchemaErrors
        node = constraint_of(req)
    except SchemaError as exc:
        assert str(exc), req
        return
    assert node is None or choices or schema, req

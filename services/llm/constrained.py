"""Constrained decoding: the model may only write text that a JSON schema (a practical subset)
or a list of allowed strings accepts. The constraint is a character-level pushdown automaton
over immutable states, so testing whether a token may come next is a handful of steps, and the
decoder checks tokens in order of the model's preference until one fits. When the token budget
runs out, the shortest completion is appended, so the output is always in the language.

Supported schema keywords: type (object, array, string, integer, number, boolean, null), enum,
const, properties (all emitted, in order), items, minItems, maxItems, maxLength. Output is
compact JSON (no whitespace), and strings take no escapes."""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

MAX_STRING = 64
MAX_NUMBER_DIGITS = 12
SUPPORTED = {
    "type",
    "enum",
    "const",
    "properties",
    "items",
    "minItems",
    "maxItems",
    "maxLength",
    "required",
    "additionalProperties",
    "title",
    "description",
    "$schema",
}


class SchemaError(ValueError):
    """A schema outside the supported subset."""


# Compiled nodes ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Lit:
    options: tuple[str, ...]  # exact texts, e.g. '"Apple"' or 'true'


@dataclass(frozen=True)
class Str:
    max_len: int


@dataclass(frozen=True)
class Num:
    integer: bool


@dataclass(frozen=True)
class Obj:
    fields: tuple[tuple[str, object], ...]  # ('"key"', node)


@dataclass(frozen=True)
class Arr:
    item: object
    min_items: int
    max_items: int


MAX_SCHEMA_DEPTH = 16  # nesting of objects and arrays; deeper is refused, not recursed into
MAX_SCHEMA_NODES = 2000  # properties, items and enum values in all


def compile_schema(schema: dict, _depth: int = 0, _count: list[int] | None = None) -> object:
    count = _count if _count is not None else [0]
    count[0] += 1
    if _depth > MAX_SCHEMA_DEPTH:
        raise SchemaError(f"the schema nests deeper than {MAX_SCHEMA_DEPTH}")
    if count[0] > MAX_SCHEMA_NODES:
        raise SchemaError(f"the schema has more than {MAX_SCHEMA_NODES} parts")
    if not isinstance(schema, dict):
        raise SchemaError(f"a schema is an object, got {type(schema).__name__}")
    unknown = set(schema) - SUPPORTED
    if unknown:
        raise SchemaError(f"unsupported schema keywords: {sorted(unknown)}")
    if "const" in schema:
        return Lit((json.dumps(schema["const"], separators=(",", ":")),))
    if "enum" in schema:
        if not isinstance(schema["enum"], list) or not schema["enum"]:
            raise SchemaError("enum is an empty or not a list")
        count[0] += len(schema["enum"])
        if count[0] > MAX_SCHEMA_NODES:
            raise SchemaError(f"the schema has more than {MAX_SCHEMA_NODES} parts")
        opts = tuple(dict.fromkeys(json.dumps(v, separators=(",", ":")) for v in schema["enum"]))
        for o in opts:
            if "\\" in o:
                raise SchemaError(f"enum values take no escapes: {o}")
        return Lit(opts)
    typ = schema.get("type")
    if typ == "object":
        props = schema.get("properties", {})
        if not isinstance(props, dict):
            raise SchemaError("properties must be an object")
        return Obj(tuple((json.dumps(k), compile_schema(v, _depth + 1, count)) for k, v in props.items()))
    if typ == "array":
        if "items" not in schema:
            raise SchemaError("an array needs items")
        lo, hi = _int(schema.get("minItems", 0), "minItems"), _int(schema.get("maxItems", 8), "maxItems")
        if lo < 0 or hi < lo or hi > 1024:
            raise SchemaError(f"bad array bounds {lo}..{hi} (at most 1024 items)")
        return Arr(compile_schema(schema["items"], _depth + 1, count), lo, hi)
    if typ == "string":
        return Str(max(1, min(_int(schema.get("maxLength", MAX_STRING), "maxLength"), 4096)))
    if typ in ("integer", "number"):
        return Num(typ == "integer")
    if typ == "boolean":
        return Lit(("true", "false"))
    if typ == "null":
        return Lit(("null",))
    raise SchemaError(f"unsupported or missing type: {typ!r}")


def strict_schema(schema: dict) -> dict:
    """The schema as the automaton reads it, for an engine that enforces JSON Schema itself:
    every property required and no others (the automaton emits all of them), and the default
    string and array bounds made explicit. Call it on a schema compile_schema accepted."""
    out = {k: v for k, v in schema.items() if k not in ("title", "description", "$schema")}
    typ = schema.get("type")
    if "const" in schema or "enum" in schema:
        return out
    if typ == "object":
        props = schema.get("properties", {})
        out["properties"] = {k: strict_schema(v) for k, v in props.items()}
        out["required"] = list(props)
        out["additionalProperties"] = False
    elif typ == "array":
        out["items"] = strict_schema(schema["items"])
        out.setdefault("maxItems", 8)
    elif typ == "string":
        out["maxLength"] = max(1, min(schema.get("maxLength", MAX_STRING), 4096))
        out["pattern"] = '^[^"\\\\]*$'  # no escapes, as the automaton writes strings
    elif typ == "integer":  # the automaton writes at most MAX_NUMBER_DIGITS digits
        bound = 10**MAX_NUMBER_DIGITS - 1
        out["minimum"] = max(schema.get("minimum", -bound), -bound)
        out["maximum"] = min(schema.get("maximum", bound), bound)
    return out


def _int(value, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise SchemaError(f"{what} must be an integer, got {value!r:.40}")
    return value


def choices_node(choices: Sequence[str]) -> Lit:
    opts = tuple(dict.fromkeys(c for c in choices if c))
    if not opts:
        raise SchemaError("choices are empty")
    return Lit(opts)


# States: a tuple of frames, innermost last. An empty tuple is a finished document. ------------
# Frames: ("lit", node, prefix) ("str", node, n, closed) ("num", node, text)
#         ("obj", node, index, phase) phase: 0 before '{', 1 reading key, 2 ':' next, 4 reading value,
#                                     3 after a value (',' or '}' next)
#         ("arr", node, count, phase) phase: 0 before '[', 1 item or ']' next, 2 item done


def start(node: object) -> tuple:
    return (_frame(node),)


def _frame(node: object) -> tuple:
    if isinstance(node, Lit):
        return ("lit", node, "")
    if isinstance(node, Str):
        return ("str", node, -1, False)  # -1: opening quote not yet seen
    if isinstance(node, Num):
        return ("num", node, "")
    if isinstance(node, Obj):
        return ("obj", node, 0, 0)
    return ("arr", node, 0, 0)


def _complete(frame: tuple) -> bool:
    """Whether the innermost frame may end here (so a following character goes to its parent)."""
    kind = frame[0]
    if kind == "lit":
        return frame[2] in frame[1].options
    if kind == "str":
        return frame[3]
    if kind == "num":
        t = frame[2]
        return bool(t) and t[-1].isdigit()
    return False  # objects and arrays pop themselves on their closing bracket


def _pop(state: tuple) -> tuple:
    """Remove the finished innermost frame and advance its parent."""
    rest = state[:-1]
    if not rest:
        return rest
    parent = rest[-1]
    if parent[0] == "obj":
        _, node, i, phase = parent
        return rest[:-1] + ((("obj", node, i, 2) if phase == 1 else ("obj", node, i + 1, 3)),)
    _, node, n, _ = parent
    return rest[:-1] + (("arr", node, n + 1, 2),)


def feed(state: tuple | None, ch: str) -> tuple | None:
    """The state after one more character, or None if the character is not allowed."""
    while state:
        top = state[-1]
        kind = top[0]
        if kind == "lit":
            prefix = top[2] + ch
            if any(o.startswith(prefix) for o in top[1].options):
                new = state[:-1] + (("lit", top[1], prefix),)
                # a literal that no longer option extends is done at once
                if prefix in top[1].options and not any(
                    len(o) > len(prefix) and o.startswith(prefix) for o in top[1].options
                ):
                    return _pop(new)
                return new
            if _complete(top):
                state = _pop(state)
                continue
            return None
        if kind == "str":
            _, node, n, closed = top
            if n < 0:
                return state[:-1] + (("str", node, 0, False),) if ch == '"' else None
            if ch == '"':
                return _pop(state)
            if ch == "\\" or ord(ch) < 0x20 or ch == "\ufffd" or n >= node.max_len:
                return None
            return state[:-1] + (("str", node, n + 1, False),)
        if kind == "num":
            _, node, t = top
            ok = False
            if ch == "-":
                ok = t == ""
            elif ch.isdigit() and ch.isascii():
                digits = sum(c.isdigit() for c in t)
                int_part = t.split(".")[0].lstrip("-")
                ok = digits < MAX_NUMBER_DIGITS and not (int_part == "0" and "." not in t)
            elif ch == ".":
                # a point needs a digit after it, so not once the digits are used up
                ok = (
                    not node.integer
                    and "." not in t
                    and bool(t)
                    and t[-1].isdigit()
                    and sum(c.isdigit() for c in t) < MAX_NUMBER_DIGITS
                )
            if ok:
                return state[:-1] + (("num", node, t + ch),)
            if _complete(top):
                state = _pop(state)
                continue
            return None
        if kind == "obj":
            _, node, i, phase = top
            if phase == 0:
                if ch != "{":
                    return None
                if not node.fields:
                    return state[:-1] + (("obj", node, 0, 3),)
                return state[:-1] + (("obj", node, 0, 1), ("lit", Lit((node.fields[0][0],)), ""))
            if phase == 2:
                if ch != ":":
                    return None
                return state[:-1] + (("obj", node, i, 4), _frame(node.fields[i][1]))
            if phase == 3:
                if i < len(node.fields):
                    return (
                        state[:-1] + (("obj", node, i, 1), ("lit", Lit((node.fields[i][0],)), ""))
                        if ch == ","
                        else None
                    )
                return _pop(state) if ch == "}" else None
            return None
        # array
        _, node, n, phase = top
        if phase == 0:
            return state[:-1] + (("arr", node, 0, 1),) if ch == "[" else None
        if phase == 1:  # first item or an empty array
            if ch == "]" and node.min_items == 0:
                return _pop(state)
            if node.max_items == 0:
                return None
            return feed(state + (_frame(node.item),), ch)
        if ch == "]" and n >= node.min_items:
            return _pop(state)
        if ch == "," and n < node.max_items:
            return state + (_frame(node.item),)
        return None
    return None  # the document is complete; nothing may follow


def feed_text(state: tuple | None, text: str) -> tuple | None:
    for ch in text:
        state = feed(state, ch)
        if state is None:
            return None
    return state


def done(state: tuple | None) -> bool:
    """Whether the text so far may end here."""
    if state is None:
        return False
    while state:
        if not _complete(state[-1]):
            return False
        state = _pop(state)
    return True


def shortest(node: object) -> str:
    if isinstance(node, Lit):
        return min(node.options, key=len)
    if isinstance(node, Str):
        return '""'
    if isinstance(node, Num):
        return "0"
    if isinstance(node, Obj):
        return "{" + ",".join(f"{k}:{shortest(v)}" for k, v in node.fields) + "}"
    return "[" + ",".join(shortest(node.item) for _ in range(node.min_items)) + "]"


def completion(state: tuple) -> str:
    """The shortest text that finishes the document from this state."""
    out = []
    while state:
        top = state[-1]
        kind = top[0]
        if kind == "lit":
            rest = min((o for o in top[1].options if o.startswith(top[2])), key=len)[len(top[2]) :]
            out.append(rest)
            state = feed_text(state, rest) if rest else _pop(state)
            continue
        if kind == "str":
            piece = '""' if top[2] < 0 else '"'
        elif kind == "num":
            t = top[2]
            piece = "0" if not t or not t[-1].isdigit() else ""
            if not piece:
                state = _pop(state)
                continue
        elif kind == "obj":
            _, node, i, phase = top
            if phase == 0:
                piece = shortest(node)
            elif phase == 2:
                piece = ":" + shortest(node.fields[i][1])
            elif phase == 3:
                piece = "".join(f",{k}:{shortest(v)}" for k, v in node.fields[i:]) + "}"
            else:
                raise AssertionError("an object reading a key or value is never innermost")
        else:
            _, node, n, phase = top
            if phase == 0:
                piece = shortest(node)
            else:
                need = max(0, node.min_items - n)
                lead = "," if phase == 2 else ""
                piece = (lead + ",".join(shortest(node.item) for _ in range(need)) if need else "") + "]"
        out.append(piece)
        state = feed_text(state, piece)
        if state is None:
            raise AssertionError("completion left the language")  # a bug, never input
    return "".join(out)


def accepts(node: object, text: str) -> bool:
    return done(feed_text(start(node), text))


def finish(node: object, prefix: str) -> str | None:
    """A prefix of the language completed by its shortest ending (what `decode` appends when the
    budget runs out), or None when it is no such prefix, even with the whitespace between JSON
    tokens and the \\u escapes (which other engines' grammars allow and ours does not) taken out."""
    compact = _without_whitespace_between_tokens(prefix)
    unescaped = re.sub(r"\\u([0-9a-fA-F]{4})", lambda m: chr(int(m.group(1), 16)), compact)  # "\u0101" -> "ā"
    for text in (prefix, compact, unescaped):
        state = feed_text(start(node), text)
        if state is not None:
            return text if done(state) else text + completion(state)
    return None


def _without_whitespace_between_tokens(text: str) -> str:
    out, in_string, escaped = [], False, False
    for ch in text:
        if in_string:
            out.append(ch)
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            out.append(ch)
            in_string = True
        elif not ch.isspace():
            out.append(ch)
    return "".join(out)


# The decoder ---------------------------------------------------------------------------------


@dataclass
class Decoded:
    token_ids: list[int]
    text: str
    finish_reason: str  # "stop" (constraint complete), "length" (budget hit, completion appended)


INTERRUPT_EVERY = 2048  # tokens of a full-vocabulary scan between calls of decode's `interrupt`


def decode(
    next_logits: Callable[[list[int]], np.ndarray],
    vocab: Sequence[str],
    eos_id: int,
    node: object,
    max_tokens: int,
    temperature: float = 0.0,
    top_p: float = 1.0,
    rng: np.random.Generator | None = None,
    shortlist: int = 64,
    interrupt: Callable[[], None] = lambda: None,
) -> Decoded:
    """Generate under `node`: at each step the model's logits over the vocabulary are ranked
    and the first tokens that keep the text in the language are kept (all of them are scanned
    when none of the shortlist fits). Greedy at temperature 0, otherwise nucleus sampling over
    the allowed shortlist. `vocab[i]` is the text of token i ("" for special tokens).
    interrupt: called every INTERRUPT_EVERY tokens of a full scan (each checked against every
    choice, the slow part); it raises to stop the decoding (the caller's deadline)."""
    rng = rng or np.random.default_rng(0)
    state = start(node)
    ids: list[int] = []
    text = ""
    for _ in range(max_tokens):
        logits = np.asarray(next_logits(ids), dtype=np.float64)
        finished = done(state)
        allowed: list[tuple[int, tuple | None]] = []
        order = np.argsort(-logits)
        for scan in (order[:shortlist], order[shortlist:]):
            for k, tid in enumerate(scan):
                if k and k % INTERRUPT_EVERY == 0:
                    interrupt()
                tid = int(tid)
                if tid == eos_id:
                    if finished:
                        allowed.append((tid, None))
                    continue
                piece = vocab[tid] if tid < len(vocab) else ""
                if not piece:
                    continue
                nxt = feed_text(state, piece)
                if nxt is not None:
                    allowed.append((tid, nxt))
                    if temperature <= 0:
                        break
            if allowed and (temperature <= 0 or len(allowed) >= 8):
                break
        if not allowed:  # nothing fits (cannot happen while single characters are tokens)
            break
        if temperature <= 0:
            tid, nxt = allowed[0]
        else:
            ls = np.array([logits[t] for t, _ in allowed]) / temperature
            p = np.exp(ls - ls.max())
            p /= p.sum()
            keep = np.cumsum(np.sort(p)[::-1]) <= max(top_p, 1e-9)
            keep[0] = True
            idx = np.argsort(-p)[: int(keep.sum())]
            q = p[idx] / p[idx].sum()
            tid, nxt = allowed[int(idx[rng.choice(len(idx), p=q)])]
        if tid == eos_id:
            return Decoded(ids, text, "stop")
        ids.append(tid)
        text += vocab[tid]
        state = nxt
        if not state:  # the document is complete: nothing else may follow
            return Decoded(ids, text, "stop")
    if done(state):
        return Decoded(ids, text, "stop")
    return Decoded(ids, text + completion(state), "length")

"""Natural language to formal language, as the dissertation does it (section 4.5): a template
(Action and Object and a location, or a Navigation template), then formalize, parameterize and
check the arguments against ALFRED's CamelCase classes. Template sources are pluggable: an
LLM (the dissertation's one-shot prompt) or `rule_template`, a fast lexical one."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass

from ..common.alfred.vocabulary import mentions, to_class, words

ARTICLES = {
    "a",
    "an",
    "the",
    "and",
    "in",
    "on",
    "into",
    "onto",
    "to",
    "of",
    "from",
    "at",
    "with",
    "inside",
    "top",
    "it",
    "its",
    "then",
    "up",
    "down",
    "some",
    "that",
    "this",
    "over",
    "off",
    "out",
    "for",
    "under",
}
LOCATION_KEYS = ("From", "Into", "On", "To", "In", "Onto", "Location", "Destination", "Landmark", "Target")
ACTION_VERBS = (
    "put",
    "place",
    "set",
    "drop",
    "move",
    "take",
    "pick",
    "grab",
    "get",
    "carry",
    "bring",
    "throw",
    "toss",
    "dispose",
    "turn",
    "switch",
    "examine",
    "look",
    "inspect",
    "view",
    "hold",
    "study",
    "read",
    "check",
    "observe",
    "cook",
    "heat",
    "warm",
    "microwave",
    "chill",
    "cool",
    "refrigerate",
    "freeze",
    "clean",
    "rinse",
    "wash",
    "slice",
    "cut",
    "chop",
    "open",
    "close",
    "walk",
    "go",
    "head",
    "face",
    "leave",
    "store",
    "insert",
    "deposit",
    "transfer",
    "relocate",
)
PREPOSITIONS = {"in", "into", "on", "onto", "to", "inside", "at", "under", "by", "near", "next", "beside", "within"}


class TemplateError(ValueError):
    """Model output that no repair makes into a template."""


@dataclass(frozen=True)
class MethodName:
    m_name: str
    m_args: tuple[str, ...]


def repair_json(text: str) -> dict:
    """The first JSON object in an LLM's answer, mending the usual faults (code fences,
    single quotes, trailing commas, unquoted keys, a missing closing brace)."""
    if not text or not text.strip():
        raise TemplateError("empty model output")
    s = re.sub(r"```(?:json)?", "", text)
    start = s.find("{")
    if start < 0:  # "Action: pick up\nObject: knife" without braces
        pairs = re.findall(r"^\s*\"?([A-Za-z]+)\"?\s*:\s*\"?([^\"\n]*)\"?\s*,?\s*$", s, re.M)
        if pairs:
            return {k: v.strip() for k, v in pairs}
        raise TemplateError(f"no JSON object in model output: {text[:80]!r}")
    depth, end = 0, None
    for i, c in enumerate(s[start:], start):
        depth += c == "{"
        depth -= c == "}"
        if depth == 0:
            end = i + 1
            break
    chunk = s[start:end] if end else s[start:] + "}"
    for attempt in (
        chunk,
        chunk.replace("'", '"'),
        re.sub(r",\s*([}\]])", r"\1", chunk.replace("'", '"')),
        re.sub(r"([{,]\s*)([A-Za-z_]+)\s*:", r'\1"\2":', re.sub(r",\s*([}\]])", r"\1", chunk.replace("'", '"'))),
    ):
        try:
            obj = json.loads(attempt)
        except json.JSONDecodeError:
            continue
        if isinstance(obj, dict):
            return {str(k): (" ".join(map(str, v)) if isinstance(v, list) else str(v)) for k, v in obj.items()}
    raise TemplateError(f"model output is not repairable JSON: {chunk[:80]!r}")


def is_navigation(template: dict) -> bool:
    return "Direction" in template


def formalize(template: dict) -> str:
    """{"Action": "place", "Object": "spatula", "Into": "the sink"} -> "place spatula sink"."""
    keys = ["Action", "Direction", "Preposition", "Object", *LOCATION_KEYS]
    parts = [template[k] for k in keys if template.get(k)] + [v for k, v in template.items() if k not in keys and v]
    return " ".join(w for w in words(" ".join(parts)) if w not in ARTICLES)


def parameterize(template: dict, classes: frozenset[str]) -> MethodName:
    """Action(object, location) with arguments checked against ALFRED's class names."""
    if is_navigation(template):
        landmark = template.get("Landmark") or template.get("Target") or ""
        cls = to_class(landmark, classes)
        return MethodName("GotoLocation", (cls,) if cls else ())
    action = "_".join(w for w in words(template.get("Action", "")) if w not in ARTICLES) or "do"
    args = []
    obj = to_class(template.get("Object", ""), classes)
    if obj:
        args.append(obj)
    for k in LOCATION_KEYS:
        loc = to_class(template.get(k, ""), classes)
        if loc:
            args.append(loc)
            break
    return MethodName(action, tuple(args))


def rule_template(sentence: str, classes: frozenset[str]) -> dict:
    """A template from the words alone: the first action verb, the first class mentioned
    after it, and the last class after a preposition."""
    ws = words(sentence)
    verb_at = next((i for i, w in enumerate(ws) if w in ACTION_VERBS), 0)
    action = ws[verb_at] if ws else ""
    if (
        action in ("pick", "turn", "switch", "look")
        and verb_at + 1 < len(ws)
        and ws[verb_at + 1] in ("up", "on", "off", "at")
    ):
        action = f"{action} {ws[verb_at + 1]}"
    found = mentions(" ".join(ws), classes)
    after = [(i, c) for i, c in found if i > verb_at] or found
    template = {"Action": action}
    if after:
        template["Object"] = after[0][1]
        preps = [i for i, w in enumerate(ws) if w in PREPOSITIONS]
        locs = [(i, c) for i, c in after[1:] if any(p < i for p in preps)]
        if locs:
            template["Into"] = locs[-1][1]
        elif len(after) > 1:
            template["Into"] = after[-1][1]
    return template


def name_method(sentence: str, classes: frozenset[str]) -> MethodName:
    """The dissertation's method name of a goal sentence, from the rule template."""
    return parameterize(rule_template(sentence, classes), classes)

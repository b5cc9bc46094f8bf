"""Instruction parsers: natural language to a formal goal (common.proto FormalGoal).

- `dissertation`: the dissertation's pipeline (4.5, 4.8.2): the one-shot Action/Navigation
  template prompt, JSON repair, formalize, parameterize, argument check, and the task-type
  prompt, with free generation as it did; its (m_name, m_args) mapped onto the goal's fields.
- `llm`: the same model with what we added: few-shot examples retrieved from the training
  annotations nearest to the instruction, the steps as input, output constrained to a template
  of ALFRED's vocabulary that carries every role (object, parent, movable receptacle, toggle,
  sliced), and grounding by limiting the vocabulary to the scene's classes.
- `learned`: per-field classifiers trained on the train split plus a joint, scene-grounded
  decoder (learned.py). Measured best (docs/language.md), so the default.

Every parser takes an `Instruction` and answers a `ParseResult`; bad input raises
`InstructionError` with a code, and an unreliable parse carries a low confidence."""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol

from ..common.alfred.records import TASK_TYPES
from ..common.alfred.training import TrainingSplit
from ..common.contracts import Instruction, InstructionError, ParseResult
from ..common.goal import FormalGoal
from ..common.pb import llm_pb2
from . import learned, nl2fl, parser_model

PARSERS = ("learned", "llm", "dissertation")
LOW_CONFIDENCE = 0.3
GenerateFn = Callable[[llm_pb2.GenerateRequest], llm_pb2.GenerateResponse]


def check_instruction(ins: Instruction, max_chars: int = 2000) -> Instruction:
    goal = (ins.goal or "").strip()
    if not goal and not any(s.strip() for s in ins.steps):
        raise InstructionError("empty", "the instruction is empty")
    total = len(goal) + sum(len(s) for s in ins.steps)
    if total > max_chars:
        raise InstructionError("too_long", f"the instruction has {total} characters; the limit is {max_chars}")
    if any(not re.fullmatch(r"[A-Za-z]+", c) for c in ins.scene_classes):
        raise InstructionError("bad_scene", "scene classes are CamelCase ALFRED class names")
    steps = tuple(s.strip() for s in ins.steps if s and s.strip())
    return Instruction(goal or " ".join(steps), steps, tuple(ins.scene_classes))


class Parser(Protocol):
    name: str

    def parse(self, ins: Instruction) -> ParseResult: ...


def method_form(sentence: str, fields: dict, classes: frozenset[str]) -> tuple[str, list[str]]:
    """The dissertation's (m_name, m_args): the sentence's action, the goal's arguments."""
    m = nl2fl.name_method(sentence, classes)
    args = [fields["object"]] + [fields[k] for k in ("mrecep", "parent", "toggle") if fields.get(k)]
    return m.m_name, [a for a in args if a]


def formal_goal(fields: dict, m_name: str, m_args: Sequence[str], confidence: float) -> FormalGoal:
    """The goal of a parser's field labels (the classifiers' strings: sliced is "True"/"False")."""
    return FormalGoal(
        task_type=fields.get("task_type", ""),
        object=fields.get("object", ""),
        parent=fields.get("parent", ""),
        mrecep=fields.get("mrecep", ""),
        toggle=fields.get("toggle", ""),
        sliced=str(fields.get("sliced")) == "True",
        m_name=m_name,
        m_args=tuple(m_args),
        confidence=max(0.0, min(1.0, confidence)),
    )


class LearnedParser:
    name = "learned"

    def __init__(
        self,
        model: parser_model.LearnedParserModel,
        classes: frozenset[str],
        use_steps: bool = True,
        use_scene: bool = True,
    ) -> None:
        self.model, self.classes, self.use_steps, self.use_scene = model, classes, use_steps, use_scene

    def parse(self, ins: Instruction) -> ParseResult:
        with_steps = self.use_steps and bool(ins.steps)
        P = self.model.probabilities([ins.goal], [ins.steps], with_steps)[0]
        scene = parser_model.SceneClasses.of(ins.scene_classes) if self.use_scene else None
        fields, p = self.model.decode(P, scene)
        english = learned.english_share(ins.goal + " " + " ".join(ins.steps), self.model.vocabulary)
        confidence = p * min(1.0, english / 0.6)  # mostly unknown words: not an instruction we learned
        m_name, m_args = method_form(ins.goal, fields, self.classes)
        return ParseResult(formal_goal(fields, m_name, m_args, confidence), fields)


# The dissertation's LLM pipeline --------------------------------------------------------------

TEMPLATE_SYSTEM = """The task is to identify the; Action, Object and location in the sentence if there
is one. For example, the sentence, "Pick up the yellow-handled knife against
the wall to the right of the sink." will be in the form
  Action: pick up
  Object: yellow-handled knife
  From: the wall
For sentences that instruct navigation, "Turn left to face the dresser.".
the template should be
  Action: turn
  Direction: left
  Preposition: face
  Landmark: dresser
only output the answer in JSON format"""
TEMPLATE_EXAMPLE = "Pick up the empty toilet paper roll from the floor."
# The dissertation sends this one example sentence after the system prompt (section 4.5, "we
# include an example sentence"); it is sent as one shot, with the template the system prompt
# asks for as its answer, so the goal that follows is read the same way.
TEMPLATE_EXAMPLE_ANSWER = '{"Action": "pick up", "Object": "empty toilet paper roll", "From": "the floor"}'
TASK_SYSTEM = """You are a system that identifies tasks given an instruction. the tasks are
as follows:
1.HeatandPlace (tasks that involve a heated object or a microwave or
a microwaved object)
2.PickandPlace
3.CoolandPlace (tasks that involve cooling an object or a fridge)
4.CleanandPlace
5.PickTwo
6.LookatObj
7.PickMovable
answer should be in the form: task_type = <<TASK_TYPE>> and nothing else"""
DISSERTATION_TASKS = {
    "heatandplace": "pick_heat_then_place_in_recep",
    "pickandplace": "pick_and_place_simple",
    "coolandplace": "pick_cool_then_place_in_recep",
    "cleanandplace": "pick_clean_then_place_in_recep",
    "picktwo": "pick_two_obj_and_place",
    "lookatobj": "look_at_obj_in_light",
    "pickmovable": "pick_and_place_with_movable_recep",
}


def read_task_type(answer: str) -> str | None:
    """The task type in "task_type = HeatandPlace" (or any mention of one of the seven names)."""
    flat = re.sub(r"[^a-z]", "", answer.lower())
    hits = [(flat.find(k), v) for k, v in DISSERTATION_TASKS.items() if k in flat]
    return min(hits)[1] if hits else None


def chat(system: str, user: str) -> list[llm_pb2.ChatMessage]:
    return [llm_pb2.ChatMessage(role="system", content=system), llm_pb2.ChatMessage(role="user", content=user)]


def template_messages(goal: str) -> list[llm_pb2.ChatMessage]:
    """The dissertation's template prompt: its system prompt, the one-shot example, the goal."""
    return [
        llm_pb2.ChatMessage(role="system", content=TEMPLATE_SYSTEM),
        llm_pb2.ChatMessage(role="user", content=TEMPLATE_EXAMPLE),
        llm_pb2.ChatMessage(role="assistant", content=TEMPLATE_EXAMPLE_ANSWER),
        llm_pb2.ChatMessage(role="user", content=goal),
    ]


def llm_method_name(
    goal: str, generate: GenerateFn, classes: frozenset[str], max_tokens: int = 64
) -> tuple[dict, nl2fl.MethodName]:
    """NL2FL as published: the template prompt with its one-shot sentence, free generation, JSON
    repair, formalize and parameterize. An answer no repair makes into a template gives ({}, an
    empty name)."""
    raw = generate(
        llm_pb2.GenerateRequest(messages=template_messages(goal), max_tokens=max_tokens, temperature=0.0)
    ).text
    try:
        template = nl2fl.repair_json(raw)
        return template, nl2fl.parameterize(template, classes)
    except nl2fl.TemplateError:
        return {}, nl2fl.MethodName("", ())


class DissertationParser:
    name = "dissertation"

    def __init__(self, generate: GenerateFn, classes: frozenset[str], max_tokens: int = 64) -> None:
        self.generate, self.classes, self.max_tokens = generate, classes, max_tokens

    def parse(self, ins: Instruction) -> ParseResult:
        template, method = llm_method_name(ins.goal, self.generate, self.classes, self.max_tokens)
        confidence = 1.0 if template else 0.0
        answer = self.generate(
            llm_pb2.GenerateRequest(messages=chat(TASK_SYSTEM, ins.goal), max_tokens=16, temperature=0.0)
        ).text
        task_type = read_task_type(answer)
        if task_type is None:
            task_type, confidence = "pick_and_place_simple", 0.0
        args = list(method.m_args)
        fields = {
            "task_type": task_type,
            "object": args[0] if args else "",
            "parent": "",
            "mrecep": "",
            "toggle": "",
            "sliced": "slice" in method.m_name.lower(),
        }
        if len(args) > 1:  # the location is the parent, or the lamp of a look-at task
            fields["toggle" if task_type == "look_at_obj_in_light" else "parent"] = args[-1]
        if not args:
            confidence = 0.0
        return ParseResult(
            formal_goal(fields, method.m_name, args, confidence), {"template": template, "task_answer": answer.strip()}
        )


# The LLM with retrieval, steps, a constrained template and grounding --------------------------


class LlmFewShotParser:
    name = "llm"

    def __init__(
        self,
        generate: GenerateFn,
        examples: Sequence[learned.Example],
        classes: frozenset[str],
        shots: int = 4,
        use_steps: bool = True,
        use_scene: bool = True,
    ) -> None:
        from sklearn.feature_extraction.text import TfidfVectorizer

        self.generate, self.classes, self.shots = generate, classes, shots
        self.use_steps, self.use_scene = use_steps, use_scene
        self.examples = list(examples)
        self.values = {f: sorted({e.labels[f] for e in self.examples}) for f in learned.FIELDS}
        self.vectorizer = TfidfVectorizer(ngram_range=(1, 2), sublinear_tf=True, min_df=2)
        self.index = self.vectorizer.fit_transform([self._text(e.goal, e.steps) for e in self.examples])

    def _text(self, goal: str, steps: Sequence[str]) -> str:
        return goal + (" " + " ".join(steps) if self.use_steps else "")

    def schema(self, scene: parser_model.SceneClasses | None) -> dict:
        def enum(f: str) -> list[str]:
            vals = [v for v in self.values[f] if v == "" or scene is None or scene.has(v)]
            return vals or self.values[f]

        props = {"task_type": {"enum": list(TASK_TYPES)}}
        props.update({f: {"enum": enum(f)} for f in ("object", "parent", "mrecep", "toggle")})
        props["sliced"] = {"type": "boolean"}
        return {"type": "object", "properties": props}

    def prompt(self, ins: Instruction) -> str:
        q = self.vectorizer.transform([self._text(ins.goal, ins.steps)])
        sims = (self.index @ q.T).toarray().ravel()
        nearest = sims.argsort()[::-1][: self.shots][::-1]  # the most similar last, nearest the question
        parts = ["Turn each household instruction into its goal as JSON.", ""]
        for i in nearest:
            e = self.examples[i]
            parts += [
                self._block(e.goal, e.steps),
                "Goal: " + json.dumps(_json_labels(e.labels), separators=(",", ":")),
                "",
            ]
        parts += [self._block(ins.goal, ins.steps), "Goal: "]
        return "\n".join(parts)

    def _block(self, goal: str, steps: Sequence[str]) -> str:
        text = f"Instruction: {goal.strip()}"
        if self.use_steps and steps:
            text += "\nSteps: " + " ".join(s.strip() for s in steps)
        return text

    def parse(self, ins: Instruction) -> ParseResult:
        if not self.use_steps:
            ins = Instruction(ins.goal, (), ins.scene_classes)
        scene = parser_model.SceneClasses.of(ins.scene_classes) if self.use_scene else None
        resp = self.generate(
            llm_pb2.GenerateRequest(
                prompt=self.prompt(ins), max_tokens=96, temperature=0.0, json_schema=json.dumps(self.schema(scene))
            )
        )
        out = json.loads(resp.text)  # constrained: always this schema
        fields = {f: (str(out[f]) if f == "sliced" else out[f]) for f in learned.FIELDS}
        fields["sliced"] = "True" if out["sliced"] else "False"
        m_name, m_args = method_form(ins.goal, fields, self.classes)
        confidence = 1.0 if resp.finish_reason == "stop" else LOW_CONFIDENCE
        return ParseResult(formal_goal(fields, m_name, m_args, confidence), out)


def _json_labels(labels: dict) -> dict:
    out = {f: labels[f] for f in learned.FIELDS}
    out["sliced"] = labels["sliced"] == "True"
    return out


def make_parser(
    name: str,
    split: TrainingSplit,
    cache_dir: Path | None,
    classes: frozenset[str],
    generate: GenerateFn | None = None,
    use_steps: bool = True,
    use_scene: bool = True,
) -> Parser:
    if name == "learned":
        model = learned.load_learned_parser(split, cache_dir)
        return LearnedParser(model, classes, use_steps, use_scene)
    if name in ("llm", "dissertation") and generate is None:
        raise ValueError(f"the {name} parser needs a generation backend")
    if name == "dissertation":
        return DissertationParser(generate, classes)
    if name == "llm":
        examples = learned.train_examples(split)
        return LlmFewShotParser(generate, examples, classes, use_steps=use_steps, use_scene=use_scene)
    raise ValueError(f"unknown parser {name!r}; parsers are {', '.join(PARSERS)}")

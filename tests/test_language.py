"""Language: constrained decoding, the dissertation's NL2FL steps, the learned parser, input
checks. The service itself is exercised in test_llm_service.py."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from htnlift.common.alfred.training import TrainingSplit
from htnlift.llm import constrained, learned, parser_model
from htnlift.llm.constrained import SchemaError, accepts, choices_node, compile_schema, decode
from htnlift.llm.nl2fl import formalize, parameterize, repair_json
from htnlift.llm.parsers import Instruction, InstructionError, check_instruction, read_task_type

from .alfred import ALFRED_ROOT as ALFRED

# A vocabulary like a byte-level BPE's: every single character, plus multi-character pieces.
CHARS = list("{}[],:\"-.0123456789 abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ_\n\\'")
VOCAB = CHARS + [
    '{"',
    '":',
    '","',
    '"}',
    "},",
    "true",
    "false",
    "null",
    "12",
    "3.5",
    '"A',
    "pple",
    'Apple"',
    '"Pan"',
    "Pa",
    'n"',
    "[]",
    "[{",
    "}]",
    " {",
    '"x":"',
    "é",
    "\ufffd",
]
EOS = len(VOCAB)

leaf = st.one_of(
    st.just({"type": "string", "maxLength": 6}),
    st.just({"type": "integer"}),
    st.just({"type": "number"}),
    st.just({"type": "boolean"}),
    st.just({"type": "null"}),
    st.lists(st.sampled_from(["Apple", "Pan", "PanX", "", "a b", 3, True, None]), min_size=1, max_size=4).map(
        lambda v: {"enum": v}
    ),
)
schemas = st.recursive(
    leaf,
    lambda kids: st.one_of(
        st.dictionaries(st.sampled_from(["task_type", "object", "x", "n"]), kids, max_size=3).map(
            lambda d: {"type": "object", "properties": d}
        ),
        st.tuples(kids, st.integers(0, 2), st.integers(0, 2)).map(
            lambda t: {"type": "array", "items": t[0], "minItems": min(t[1], t[2]), "maxItems": max(t[1], t[2])}
        ),
    ),
    max_leaves=6,
)


def valid(schema: dict, value) -> bool:
    """An independent check of the subset, on the parsed value."""
    if "enum" in schema:
        return any(value == v and type(value) is type(v) for v in schema["enum"])
    t = schema["type"]
    if t == "object":
        return (
            isinstance(value, dict)
            and list(value) == list(schema["properties"])
            and all(valid(s, value[k]) for k, s in schema["properties"].items())
        )
    if t == "array":
        return (
            isinstance(value, list)
            and schema["minItems"] <= len(value) <= schema["maxItems"]
            and all(valid(schema["items"], v) for v in value)
        )
    if t == "string":
        return isinstance(value, str) and len(value) <= schema["maxLength"]
    if t == "integer":
        return isinstance(value, int) and not isinstance(value, bool)
    if t == "number":
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if t == "boolean":
        return isinstance(value, bool)
    return value is None


@settings(max_examples=150, deadline=None)
@given(
    schema=schemas, seed=st.integers(0, 2**31), budget=st.integers(1, 60), temperature=st.sampled_from([0.0, 0.7, 1.5])
)
def test_constrained_decoding_never_leaves_the_schema(schema, seed, budget, temperature):
    rng = np.random.default_rng(seed)
    node = compile_schema(schema)
    out = decode(
        lambda ids: rng.normal(size=EOS + 1) * 4, VOCAB, EOS, node, max_tokens=budget, temperature=temperature, rng=rng
    )
    assert accepts(node, out.text), out.text
    assert valid(schema, json.loads(out.text)), (schema, out.text)


@settings(max_examples=100, deadline=None)
@given(
    choices=st.lists(
        st.sampled_from(["Pan", "PanX", "Apple", "pick_two_obj_and_place", "a", "ab"]), min_size=1, max_size=5
    ),
    seed=st.integers(0, 2**31),
    budget=st.integers(1, 30),
)
def test_choices_decode_to_exactly_one_of_them(choices, seed, budget):
    rng = np.random.default_rng(seed)
    out = decode(
        lambda ids: rng.normal(size=EOS + 1) * 4,
        VOCAB,
        EOS,
        choices_node(choices),
        max_tokens=budget,
        temperature=1.0,
        rng=rng,
    )
    assert out.text in choices


def test_decoding_follows_the_model_where_it_may():
    node = compile_schema({"type": "object", "properties": {"object": {"enum": ["Apple", "Pan"]}}})
    want = '{"object":"Pan"}'
    pieces = ['{"', "object", '":', '"Pan"', "}"]
    vocab = VOCAB + ["object"]

    def logits(ids):  # the model wants one fixed piece at each step, and an unquoted Pan first
        step = len(ids)
        z = np.zeros(len(vocab) + 1)
        if step < len(pieces):
            z[vocab.index(pieces[step])] = 10
        z[vocab.index("Pa")] = 20 if step == 3 else 0  # a prefix of the value is allowed too
        return z

    out = decode(logits, vocab, len(vocab), node, max_tokens=20)
    assert out.text == want and out.finish_reason == "stop"


def test_unsupported_schemas_are_refused():
    for bad in ({"type": "string", "pattern": "a+"}, {"anyOf": []}, {"enum": []}, {"type": "array"}, [1]):
        with pytest.raises(SchemaError):
            compile_schema(bad)


def test_completion_finishes_any_prefix():
    node = compile_schema(
        {
            "type": "object",
            "properties": {
                "a": {"type": "array", "items": {"type": "integer"}, "minItems": 2},
                "b": {"enum": ["xy", "x"]},
                "c": {"type": "number"},
            },
        }
    )
    doc = '{"a":[12,3],"b":"xy","c":3.5}'
    for i in range(len(doc)):
        state = constrained.feed_text(constrained.start(node), doc[:i])
        assert state is not None
        assert accepts(node, doc[:i] + constrained.completion(state))


def test_another_engines_cut_off_answer_is_finished_as_ours_would_be():
    """vLLM's grammar lets whitespace in between JSON tokens and stops at the budget mid-item:
    the answer is compacted (whitespace inside strings kept) and finished by the shortest ending."""
    node = compile_schema({"type": "array", "items": {"type": "string", "maxLength": 24}, "maxItems": 4})
    cut = '["look at a cd" \n, \n"by the  lamp" \n, \n"look'
    assert constrained.finish(node, cut) == '["look at a cd","by the  lamp","look"]'
    assert constrained.finish(node, '["a","b"]') == '["a","b"]'
    assert constrained.finish(node, '["caf\\u00e9 t') == '["café t"]'
    assert constrained.finish(node, '{"a":') is None  # not a prefix of the language at all
    from htnlift.llm.backends import checked_output

    assert checked_output(node, '[ "caf\\u00e9" ]', "vllm") == '["café"]'


# The dissertation's post-processing (section 4.5) ------------------------------------------------


def test_the_schema_another_engine_enforces_is_the_automatons_language():
    """vLLM enforces the strict schema itself: every integer it may write, the automaton accepts
    (a 13-digit count once passed vLLM's grammar and failed the automaton's check)."""
    schema = {"type": "object", "properties": {"count": {"type": "integer"}, "name": {"type": "string"}}}
    strict = constrained.strict_schema(schema)
    bound = strict["properties"]["count"]["maximum"]
    assert strict["properties"]["count"]["minimum"] == -bound and strict["required"] == ["count", "name"]
    node = compile_schema(schema)
    assert accepts(node, f'{{"count":{bound},"name":"a"}}') and accepts(node, f'{{"count":{-bound},"name":"a"}}')
    assert not accepts(node, f'{{"count":{bound * 10 + 9},"name":"a"}}')


def test_formalize_and_parameterize_the_dissertation_examples():
    classes = frozenset({"Spatula", "SinkBasin", "Knife", "Book", "Cabinet", "Dresser", "ToiletPaper", "Floor"})
    template = {"Action": "place", "Object": "spatula", "Into": "the sink"}
    assert formalize(template) == "place spatula sink"
    m = parameterize(template, classes)
    assert (m.m_name, m.m_args) == ("place", ("Spatula", "SinkBasin"))
    nav = repair_json('{"Action": "turn", "Direction": "left", "Preposition": "face", "Landmark": "dresser"}')
    assert parameterize(nav, classes).m_name == "GotoLocation" and parameterize(nav, classes).m_args == ("Dresser",)
    knife = repair_json("Action: pick up\nObject: yellow-handled knife\nFrom: the wall")
    assert parameterize(knife, classes).m_args == ("Knife",)


def test_task_type_answers_are_read_like_the_dissertation_asks():
    assert read_task_type("task_type = HeatandPlace") == "pick_heat_then_place_in_recep"
    assert read_task_type("task_type = <<PickTwo>>") == "pick_two_obj_and_place"
    assert read_task_type("The answer: Look at Obj") == "look_at_obj_in_light"
    assert read_task_type("I cannot tell") is None


def test_bad_instructions_get_a_code():
    with pytest.raises(InstructionError) as e:
        check_instruction(Instruction("   "))
    assert e.value.code == "empty"
    with pytest.raises(InstructionError) as e:
        check_instruction(Instruction("put " * 1000), max_chars=2000)
    assert e.value.code == "too_long"
    with pytest.raises(InstructionError) as e:
        check_instruction(Instruction("put it", (), ("Apple; DROP",)))
    assert e.value.code == "bad_scene"
    assert check_instruction(Instruction("", ("pick up the apple",))).goal == "pick up the apple"


# The learned parser --------------------------------------------------------------------------


def P(**fields):
    """Field distributions: field=value or field={value: p}."""
    out = {}
    for f in learned.FIELDS:
        v = fields.get(f, "" if f != "sliced" else "False")
        out[f] = v if isinstance(v, dict) else {v: 1.0}
    return out


def test_joint_decoding_keeps_the_task_types_structure():
    dist = P(
        task_type={"look_at_obj_in_light": 0.6, "pick_and_place_simple": 0.4},
        object={"Book": 1.0},
        parent={"": 0.45, "Desk": 0.55},
        toggle={"": 0.4, "DeskLamp": 0.6},
    )
    goal, _ = parser_model.joint_decode(dist)
    assert goal["task_type"] == "look_at_obj_in_light" and goal["toggle"] == "DeskLamp" and goal["parent"] == ""
    dist = P(
        task_type="pick_and_place_with_movable_recep",
        object="Spoon",
        parent="SinkBasin",
        mrecep={"": 0.8, "Mug": 0.15, "Cup": 0.05},
    )
    assert parser_model.joint_decode(dist)[0]["mrecep"] == "Mug"


def test_grounding_in_the_scene_corrects_an_object_that_is_not_there():
    dist = P(
        task_type={"pick_two_obj_and_place": 0.55, "pick_and_place_simple": 0.45},
        object={"Potato": 0.7, "Egg": 0.3},
        parent="Fridge",
        sliced={"True": 0.6, "False": 0.4},
    )
    assert parser_model.joint_decode(dist)[0]["object"] == "Potato"
    scene = parser_model.SceneClasses(Counter({"Egg": 1, "Fridge": 1}))
    goal, _ = parser_model.joint_decode(dist, scene)
    # no potato: the egg; one egg: not Pick Two; no knife: not sliced
    assert (goal["object"], goal["task_type"], goal["sliced"]) == ("Egg", "pick_and_place_simple", "False")


def test_four_of_a_kind_in_the_scene_is_evidence_for_the_goals_class():
    # ALFRED's generator sets out extra instances of what a task uses: learned from the examples
    def ex(obj, scene):
        return learned.Example("put it away", (), {"object": obj, "mrecep": ""}, scene)

    examples = (
        [ex("Mug", ("Mug",) * 4 + ("Cup",)) for _ in range(20)]
        + [ex("Cup", ("Cup",) * 4 + ("Mug",)) for _ in range(20)]
        + [ex("Cup", ("Cup", "Mug", "Mug")) for _ in range(10)]
    )
    ratios = learned.count_likelihood_ratios(examples)
    assert ratios["object"][4] > 5 > 1 > ratios["object"][1]
    dist = P(object={"Cup": 0.6, "Mug": 0.4}, parent="Cabinet")
    scene = parser_model.SceneClasses(Counter({"Cup": 1, "Mug": 4, "Cabinet": 1}))
    assert parser_model.joint_decode(dist, scene)[0]["object"] == "Cup"
    assert parser_model.joint_decode(dist, scene, count_ratios=ratios)[0]["object"] == "Mug"
    assert parser_model.joint_decode(dist, None, count_ratios=ratios)[0]["object"] == "Cup"  # no scene, no counts


def test_the_steps_pick_ups_and_put_downs_are_read_on_their_own():
    steps = (
        "Walk to the counter.",
        "Pick up the spoon.",
        "Put the spoon in the bowl.",
        "Pick up the bowl.",
        "Walk to the sink.",
        "Put the bowl in the sink.",
    )
    v = parser_model._views("Put a bowl with a spoon in the sink.", steps, use_steps=True)
    assert (v["pick"], v["pick2"], v["put1"], v["put2"]) == (steps[1], steps[3], steps[2], steps[5])
    assert v["shape"] == "npick2 nput2 nsteps6"
    assert set(parser_model._views("Put a bowl in the sink.", (), use_steps=False)) == {"goal", "goal_chars"}


def _small_train(n: int = 400):
    """Annotations of n trajectories spread evenly over the train split (it is sorted by type)."""
    from htnlift.common.alfred.layouts import scene_classes
    from htnlift.common.alfred.loader import find_trajectories, load_trajectory

    paths = find_trajectories(ALFRED / "json_2.1.0" / "train")
    ex = []
    for t in (load_trajectory(p) for p in paths[:: max(1, len(paths) // n)][:n]):
        ex += [
            learned.Example(a.task_desc, tuple(a.high_descs), learned.label_of(t), scene_classes(t, ALFRED))
            for a in t.annotations
        ]
    return ex


@pytest.mark.timeout(900)
@pytest.mark.parametrize("finetune", [False, True], ids=["encoder heads", "fine-tuned encoder"])
def test_learned_parser_training_is_reproducible_from_a_seed(finetune):
    # three trainings; a fine-tuning's cost grows with its sentences, its reproducibility does not
    ex = _small_train(16 if finetune else 150)
    a = learned.train_learned_parser(None, seed=3, examples=ex, finetune_encoder=finetune)
    b = learned.train_learned_parser(None, seed=3, examples=ex, finetune_encoder=finetune)
    assert a.goal_encoder is not None and a.goal_encoder.finetuned == finetune  # the encoder is reproduced too
    goals, steps = [e.goal for e in ex[:40]], [e.steps for e in ex[:40]]
    for with_steps in (False, True):
        assert a.probabilities(goals, steps, with_steps) == b.probabilities(goals, steps, with_steps)
    assert a.count_ratios == b.count_ratios and a.data_hash == b.data_hash
    c = learned.train_learned_parser(None, seed=4, examples=ex, finetune_encoder=finetune)
    assert c.probabilities(goals, steps, False) != a.probabilities(goals, steps, False)


def test_learned_parser_reads_real_annotations():
    from htnlift.common.alfred import load_ontology
    from htnlift.llm.parsers import LearnedParser

    from .helpers import PROJECT_CACHE

    model = learned.load_learned_parser(
        TrainingSplit.of(ALFRED), PROJECT_CACHE
    )  # the model the service loads, trained once
    parser = LearnedParser(model, load_ontology(ALFRED).world_classes)
    got = (
        parser.parse(
            Instruction(
                "Put a washed apple in the fridge.",
                ("Pick up the apple on the counter.", "Rinse the apple in the sink.", "Put the apple in the fridge."),
            )
        ).goal
    ).fields()
    assert (got["task_type"], got["object"], got["parent"]) == ("pick_clean_then_place_in_recep", "Apple", "Fridge")
    low = parser.parse(Instruction("Stellen Sie den gewaschenen Apfel in den Kühlschrank.")).goal
    assert low.confidence < 0.3


def test_keyphrases_come_from_the_llm_constrained_and_cached(tmp_path):
    from htnlift.common.config import load_config
    from htnlift.learner.keyphrases import keyphrases
    from htnlift.llm.engine import LanguageEngine

    engine = LanguageEngine(load_config(None))
    calls = []

    def generate(req):
        calls.append(req)
        return engine.generate(req)

    sentences = [
        "heat GotoLocation PickupObject GotoLocation HeatObject GotoLocation PutObject",
        "clean GotoLocation PickupObject GotoLocation CleanObject GotoLocation PutObject",
    ]
    cache = tmp_path / "kp.json"
    got = keyphrases(sentences + sentences[:1], generate, cache)
    assert len(calls) == 2 and set(got) == set(sentences)
    assert all(1 <= len(v) <= 4 and all(isinstance(k, str) and len(k) <= 24 for k in v) for v in got.values())
    again = keyphrases(sentences, lambda req: pytest.fail("asked again"), cache)
    assert again == {s: got[s] for s in sentences}

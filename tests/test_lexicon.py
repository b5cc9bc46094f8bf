"""The class names learned from train's goal sentences, and parse-eval's sentences of role-class
pairs train never has: real train data, the real learned parser."""

from __future__ import annotations

from functools import lru_cache

from htnlift.common.alfred import load_ontology
from htnlift.common.alfred.training import TrainingSplit
from htnlift.evaluation.parses import never_paired, parse_eval, training_goals
from htnlift.llm.lexicon import learn_lexicon, never_paired_sentences, words

from .alfred import ALFRED_ROOT, needs_alfred

pytestmark = needs_alfred
ONT = load_ontology(ALFRED_ROOT)
TRAIN = TrainingSplit.of(ALFRED_ROOT)


@lru_cache(maxsize=1)
def train():
    goals, labels, touched = training_goals(TRAIN)
    return goals, labels, learn_lexicon(goals, touched)


def test_a_phrase_names_a_class_when_train_says_it_of_that_class_nearly_always():
    _, _, lex = train()
    assert lex.named("Put two candles in the fridge.") >= {"Candle", "Fridge"}
    assert "SprayBottle" in lex.named("a spray bottle") and lex.names["cd"] == "CD"
    assert "to a desk" not in lex.names  # where a desk is, not its name
    # annotators say "salt shaker" of pepper shakers as often as of salt shakers: it names neither
    assert "salt shaker" not in lex.names and not lex.named("the salt shaker") & {"SaltShaker", "PepperShaker"}
    # "knife" is said of knives and butter knives: the scene has to settle it
    assert not lex.named("a knife") & {"Knife", "ButterKnife"}
    assert words("Two CDs in a glass box") == ["two", "cd", "in", "a", "glass", "box"]  # plurals folded


def test_never_paired_sentences_pair_what_train_never_paired_in_its_own_words():
    goals, labels, lex = train()
    paired = {(lab["object"], lab["parent"]) for lab in labels}
    made = never_paired_sentences(goals, labels, lex, ONT.accepts, 200, seed=3)
    assert len(made) == 200 and made == never_paired_sentences(goals, labels, lex, ONT.accepts, 200, seed=3)
    assert len({truth["object"] + truth["parent"] for _, truth in made}) > 100  # many pairs, not one
    for text, truth in made:
        assert (truth["object"], truth["parent"]) not in paired
        assert ONT.accepts(truth["parent"], truth["object"])
        assert {truth["object"], truth["parent"]} <= lex.named(text)  # both named plainly
        assert truth["task_type"] == "pick_and_place_simple" and not truth["mrecep"] and not truth["toggle"]


def test_parse_eval_scores_each_role_where_the_sentence_names_it_and_where_it_does_not():
    from htnlift.llm import learned
    from htnlift.llm.parsers import LearnedParser

    from .helpers import PROJECT_CACHE

    parser = LearnedParser(learned.load_learned_parser(TRAIN, PROJECT_CACHE), ONT.world_classes)
    goals, labels, lex = train()
    items = never_paired(goals, labels, lex, ONT.accepts, 40, seed=0)
    report = parse_eval(parser.parse, "learned", None, ALFRED_ROOT, "goal", False, items=items, lexicon=lex)
    assert report["annotations"] == 40
    assert report["by_naming"]["object"]["named"]["annotations"] == 40  # every object named: made so
    assert "unnamed" not in report["by_naming"]["parent"]
    assert 0.0 <= report["exact_match"] <= 1.0


def test_parse_eval_refuses_a_never_paired_count_it_cannot_make_before_reading_train(capsys):
    import pytest

    from htnlift.cli import main

    for argv, says in (
        (["--never-paired", "0"], "1 to 100000"),
        (["--never-paired", "-3"], "1 to 100000"),
        (["--never-paired", "100001"], "1 to 100000"),
        ([], "one of them"),
        (["--never-paired", "5", "--data", str(ALFRED_ROOT)], "one of them"),
    ):
        assert main(["parse-eval", *argv]) == 2, argv
        assert says in capsys.readouterr().err, argv
    with pytest.raises(SystemExit):  # not a number: argparse's own usage error
        main(["parse-eval", "--never-paired", "many"])

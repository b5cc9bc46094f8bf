"""`htnlift bench language-roles`: docs/language-roles.md, whether the learned parser reads each
role from the words that name it, on the floor-plan holdout (10 floor plans held out, seed 0;
the parser and the lexicon trained without them):

- the holdout's annotations, each role's accuracy where the sentence names the true class
  plainly (by the lexicon learned from train, llm/lexicon.py) and where it does not;
- sentences of object-parent pairs no training goal has (the ontology allowing them), made of
  train's own pick-and-place sentences: a parser that learned which classes go together fails
  them."""

from __future__ import annotations

from pathlib import Path

from ..common.alfred import load_ontology
from ..common.alfred.layouts import scene_classes
from ..common.alfred.training import TrainingSplit, floor_plans_to_hold_out
from ..common.contracts import Instruction
from ..common.goal import FormalGoal
from ..llm.learned import load_learned_parser
from ..llm.lexicon import ROLES, learn_lexicon
from ..llm.parsers import LearnedParser
from .parses import never_paired, parse_eval, training_goals
from .reports import Headline, publish

COMMAND = "htnlift bench language-roles"
HELD_FLOOR_PLANS, SEED = 10, 0
NEVER_PAIRED = 1000


def holdout_items(train_dir: Path, held: frozenset[str], alfred_root: Path, steps: bool, scene: bool) -> list:
    """(Instruction, truth) of every annotation of the held-out floor plans' trajectories."""
    items = []
    for traj in TrainingSplit(train_dir).trajectories():
        if traj.floor_plan not in held:
            continue
        truth = FormalGoal.from_trajectory(traj).fields()
        classes = scene_classes(traj, alfred_root) if scene else ()
        for a in traj.annotations:
            items.append((Instruction(a.task_desc, tuple(a.high_descs) if steps else (), classes), truth))
    return items


def _naming_cells(r: dict) -> str:
    cells = []
    for role in ROLES:
        by = r["by_naming"].get(role, {})
        for kind in ("named", "unnamed"):
            b = by.get(kind)
            cells.append(f"{b['accuracy']:.1%} ({b['annotations']})" if b else "-")
    return " | ".join(cells)


def bench_language_roles(config, out: Path) -> None:
    train = config.training_split.directory
    held = frozenset(floor_plans_to_hold_out(train, HELD_FLOOR_PLANS, SEED))
    split = TrainingSplit(train, held)
    goals, labels, touched = training_goals(split)
    lexicon = learn_lexicon(goals, touched)
    model = load_learned_parser(split, config.cache_path, progress=True)
    ont = load_ontology(config.alfred_path)
    parser = LearnedParser(model, ont.world_classes)
    runs = {}
    for key, steps, scene in (("goal+steps, scene", True, True), ("goal, no scene", False, False)):
        items = holdout_items(train, held, config.alfred_path, steps, scene)
        runs[key] = parse_eval(
            parser.parse, "learned", None, config.alfred_path, "goal+steps" if steps else "goal", scene,
            items=items, lexicon=lexicon,
        )  # fmt: skip
    made = never_paired(goals, labels, lexicon, ont.accepts, NEVER_PAIRED, SEED)
    pairs = len({(t["object"], t["parent"]) for _, t in made})
    never = parse_eval(parser.parse, "learned", None, config.alfred_path, "goal", False, items=made, lexicon=lexicon)
    role_cols = " | ".join(f"{r} named | {r} unnamed" for r in ROLES)
    lines = [
        "# Language: does the parser read each role from the words that name it",
        "",
        f"Regenerate with `{COMMAND}`. The learned parser (goal sentence and steps, the default) "
        f"trained on the train split less {HELD_FLOOR_PLANS} floor plans held out with seed {SEED} "
        f"({', '.join(sorted(held))}); the lexicon (llm/lexicon.py) learned from the same annotations: a "
        "phrase names a class when, in at least 90% of the at least 5 training sentences holding it, the "
        "demonstration touched that class (a role of its goal, or what the expert picked up from or acted "
        f"on) and no other that often ({len(lexicon.names)} phrases).",
        "",
        "## The held-out floor plans' annotations",
        "",
        "Each role's accuracy over the annotations whose goal has it, where the goal sentence names the "
        "true class plainly and where it does not (annotations in brackets).",
        "",
        f"| inputs | annotations | exact match | {role_cols} |",
        "| --- | ---: | ---: |" + " ---: | ---: |" * len(ROLES),
    ]
    for key, r in runs.items():
        lines.append(f"| {key} | {r['annotations']} | {r['exact_match']:.1%} | {_naming_cells(r)} |")
    lines += [
        "",
        "## Object-parent pairs train never has",
        "",
        f"{NEVER_PAIRED} goal sentences ({pairs} pairs): train's pick-and-place sentences that name their "
        "object and parent plainly, the two names swapped for those of an object and a parent class no "
        "training goal pairs, in any task type, where the ontology lets that parent hold that object. "
        "Goal sentence only, no scene.",
        "",
        "| sentences | exact match | task type | object | parent | mrecep | toggle |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        f"| {never['annotations']} | {never['exact_match']:.1%} | "
        + " | ".join(f"{never['by_field'][f]:.1%}" for f in ("task_type", "object", "parent", "mrecep", "toggle"))
        + " |",
        "",
        "Examples (sentence: what the parser read, when wrong):",
        "",
    ]
    for text, truth in made[:8]:
        got = parser.parse(Instruction(text, (), ())).goal.fields()
        wrong = {f: got[f] for f in ("task_type", "object", "parent", "mrecep", "toggle") if got[f] != truth[f]}
        lines.append(f"- {text} ({truth['object']}, {truth['parent']}): " + (str(wrong) if wrong else "right"))
    publish(
        out,
        lines,
        [
            Headline(
                "language: roles named plainly, and class pairs train never has",
                f"never-paired sentences {never['exact_match']:.1%} exact; holdout annotations "
                f"{runs['goal+steps, scene']['exact_match']:.1%}",
                f"train, {HELD_FLOOR_PLANS} floor plans held out with seed {SEED}",
            )
        ],
        holdout={
            k: {kk: r[kk] for kk in ("annotations", "exact_match", "by_field", "by_naming")} for k, r in runs.items()
        },
        never_paired={k: never[k] for k in ("annotations", "exact_match", "by_field")},
    )

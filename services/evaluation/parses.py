"""`htnlift parse-eval`: every annotation of the trajectories under a directory parsed and
compared with the trajectory's ground truth (task_type and pddl_params). The parser sees the
goal sentence, optionally the steps, and optionally the classes of the scene (one entry per
object instance, plus the floor plan's fixed receptacles): never the goal, the type or the plan."""

from __future__ import annotations

import time
from collections import Counter, defaultdict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from ..common.alfred.layouts import scene_classes
from ..common.alfred.loader import iter_trajectories
from ..common.contracts import Instruction, InstructionError, ParseResult
from ..common.goal import FIELDS, FormalGoal
from ..llm.lexicon import ROLES, Lexicon, never_paired_sentences, touched_classes

ParseFn = Callable[[Instruction], ParseResult]


def annotations(data_dir: Path, alfred_root: Path, with_steps: bool, with_scene: bool, limit: int | None = None):
    """(Instruction, truth) for every annotation, in a fixed order."""
    out = []
    for traj in iter_trajectories(data_dir):
        truth = FormalGoal.from_trajectory(traj).fields()
        scene = scene_classes(traj, alfred_root) if with_scene else ()
        for a in traj.annotations:
            out.append((Instruction(a.task_desc, tuple(a.high_descs) if with_steps else (), scene), truth))
    if not out:
        raise FileNotFoundError(f"no trajectories with annotations under {data_dir}")
    if limit is not None and limit < len(out):
        step = len(out) / limit  # evenly spread, so every task type is represented
        out = [out[int(i * step)] for i in range(limit)]
    return out


def training_goals(split) -> tuple[list[str], list[dict], list[set[str]]]:
    """The training split's goal sentences, their goals' fields and the classes their
    demonstrations touched (llm.lexicon.touched_classes), for the lexicon."""
    goals, labels, touched = [], [], []
    for traj in split.trajectories():
        truth, classes = FormalGoal.from_trajectory(traj).fields(), touched_classes(traj)
        for a in traj.annotations:
            goals.append(a.task_desc)
            labels.append(truth)
            touched.append(classes)
    if not goals:
        raise FileNotFoundError(f"no training annotations in {split.directory}")
    return goals, labels, touched


def never_paired(
    goals: list[str], labels: list[dict], lexicon: Lexicon, accepts, n: int, seed: int = 0
) -> list[tuple[Instruction, dict]]:
    """(Instruction, truth) of n goal sentences whose object-parent pair train (goals, labels:
    training_goals) never has (llm.lexicon.never_paired_sentences), with no steps and no scene."""
    sentences = never_paired_sentences(goals, labels, lexicon, accepts, n, seed)
    return [(Instruction(text, (), ()), truth) for text, truth in sentences]


def parse_eval(
    parse: ParseFn,
    parser_name: str,
    data_dir: Path | None,
    alfred_root: Path,
    inputs: str = "goal+steps",
    with_scene: bool = True,
    limit: int | None = None,
    progress: bool = True,
    concurrency: int = 1,
    items: list[tuple[Instruction, dict]] | None = None,
    lexicon: Lexicon | None = None,
) -> dict:
    """The parses of every annotation under data_dir (or of the given items) against their truth;
    with a lexicon, each role's accuracy where the sentence names the true class plainly and
    where it does not."""
    if inputs not in ("goal", "goal+steps"):
        raise ValueError(f"inputs are goal or goal+steps, not {inputs!r}")
    if items is None:
        if data_dir is None:
            raise ValueError("parse-eval needs the annotations' directory or its own sentences")
        items = annotations(data_dir, alfred_root, inputs == "goal+steps", with_scene, limit)
    from tqdm import tqdm

    by_naming: dict[tuple[str, str], list[bool]] = defaultdict(list)  # (role, named|unnamed) -> right?

    field_right = Counter()
    by_type: dict[str, list[bool]] = defaultdict(list)
    confusion = Counter()
    rejected = Counter()
    low = 0
    if not 1 <= concurrency <= 64:
        raise ValueError(f"concurrency is 1 to 64, not {concurrency}")

    def attempt(ins):
        try:
            return parse(ins)
        except InstructionError as exc:
            return exc

    t0 = time.perf_counter()
    # with concurrency > 1 the parses are in flight together (a batching backend answers them
    # in one pass); the results are taken in the annotations' order either way
    with ThreadPoolExecutor(concurrency) as pool:
        results = pool.map(attempt, [ins for ins, _ in items])
        bar = tqdm(total=len(items), desc=f"parse-eval {parser_name}", unit="ann", disable=not progress)
        for result, (ins, truth) in zip(results, items):
            bar.update()
            named = lexicon.named(ins.goal) if lexicon is not None else set()
            for role in ROLES if lexicon is not None else ():
                if truth[role]:
                    got_role = "" if isinstance(result, InstructionError) else result.goal.fields()[role]
                    by_naming[(role, "named" if truth[role] in named else "unnamed")].append(got_role == truth[role])
            if isinstance(result, InstructionError):
                rejected[result.code] += 1
                by_type[truth["task_type"]].append(False)
                continue
            got = result.goal.fields()
            ok = True
            for f in FIELDS:
                if got[f] == truth[f]:
                    field_right[f] += 1
                else:
                    ok = False
                    confusion[(f, truth[f], got[f])] += 1
            low += result.goal.confidence < 0.3
            by_type[truth["task_type"]].append(ok)
        bar.close()
    seconds = time.perf_counter() - t0
    n = len(items)
    return {
        "annotations": n,
        "parser": parser_name,
        "inputs": inputs,
        "scene_grounding": with_scene,
        "data": str(data_dir) if data_dir is not None else "",
        "exact_match": round(sum(sum(v) for v in by_type.values()) / n, 4),
        "by_field": {f: round(field_right[f] / n, 4) for f in FIELDS},
        "by_task_type": {
            t: {"annotations": len(v), "exact_match": round(sum(v) / len(v), 4)} for t, v in sorted(by_type.items())
        },
        "instructions_per_second": round(n / seconds, 2) if seconds > 0 else None,
        "confusion": [
            {"field": f, "truth": a, "predicted": b, "count": c} for (f, a, b), c in confusion.most_common(15)
        ],
        "low_confidence": low,
        # per role, over the annotations whose goal has one: accuracy where the sentence names the
        # true class plainly (by the lexicon learned from train) and where it does not
        "by_naming": {
            role: {
                kind: {"annotations": len(v), "accuracy": round(sum(v) / len(v), 4)}
                for (r, kind), v in sorted(by_naming.items())
                if r == role
            }
            for role in ROLES
            if any(r == role for r, _ in by_naming)
        },
        "rejected": dict(rejected),
        "seconds": round(seconds, 1),
    }

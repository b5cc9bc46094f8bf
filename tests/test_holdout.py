"""The floor-plan holdout: which of the train split's floor plans are held out, that nothing
learned for it (the parser, the search prior, the receptacle priors, the domains) saw them, and
`htnlift eval --holdout-floorplans` running only their episodes."""

from __future__ import annotations

import json
from collections import Counter

import pytest

from htnlift.common.alfred import load_ontology, load_trajectory
from htnlift.common.alfred.training import TrainingSplit, floor_plans_to_hold_out
from htnlift.common.config import load_config
from htnlift.common.domain_store import resolve
from htnlift.controller.policy.search import learn_search_prior
from htnlift.evaluation.episode_tools import holdout_domain_store
from htnlift.sim.knowledge import learn_train_knowledge

from .alfred import ALFRED_ROOT, VALID_SEEN, needs_alfred
from .helpers import PROJECT_CACHE, run_cli
from .warm import HOLDOUT

pytestmark = [needs_alfred, pytest.mark.timeout(1200)]
TRAIN = TrainingSplit.of(ALFRED_ROOT).directory
FULL = TrainingSplit.of(ALFRED_ROOT)


def pickups(prior) -> int:
    return sum(n for row in prior.counts.values() for n in row.values())


def test_floor_plans_held_out_are_a_function_of_the_seed():
    a = floor_plans_to_hold_out(TRAIN, 5, 0)
    assert a == floor_plans_to_hold_out(TRAIN, 5, 0) and len(set(a)) == 5 and list(a) == sorted(a)
    assert a != floor_plans_to_hold_out(TRAIN, 5, 1)
    assert set(a) <= {t.floor_plan for t in FULL.trajectories()}
    for n in (0, 108, -1):  # the split has 108 floor plans: at least one must stay to train on
        with pytest.raises(ValueError, match="can hold out 1 to 107"):
            floor_plans_to_hold_out(TRAIN, n, 0)


def test_nothing_learned_without_a_floor_plan_saw_it():
    held = floor_plans_to_hold_out(TRAIN, 3, 0)
    split = TrainingSplit.of(ALFRED_ROOT, held)
    full = list(FULL.trajectories())
    kept = list(split.trajectories())
    assert not any(t.floor_plan in held for t in kept)
    assert len(kept) == sum(t.floor_plan not in held for t in full) < len(full)
    # its own cache key: a parser trained without them is never taken for the full one
    assert split.key() != FULL.key() and split.key().startswith(FULL.key() + "-minus-")
    assert split.key() == TrainingSplit.of(ALFRED_ROOT, reversed(held)).key()
    # the search prior counts exactly the pickups of the demonstrations kept
    assert pickups(learn_search_prior(kept)) == pickups(learn_search_prior(full)) - pickups(
        learn_search_prior([t for t in full if t.floor_plan in held])
    )
    ont = load_ontology(ALFRED_ROOT)
    samples = lambda tk: sum(p.samples for p in tk.priors.values())  # noqa: E731
    assert samples(learn_train_knowledge(kept, ont)) < samples(learn_train_knowledge(full, ont))


def test_holdout_eval_runs_only_held_out_floor_plans_with_what_was_learned_without_them(tmp_path):
    """The tests' holdout (tests/warm.py trains what it needs once per cache)."""
    n, seed = HOLDOUT
    out = tmp_path / "summary.json"
    p = run_cli(["eval", "--holdout-floorplans", str(n), "--seed", str(seed), "--limit", "3", "--json", str(out)], 1100)
    assert p.returncode == 0, p.stderr[-3000:]
    summary = json.loads(out.read_text())
    held = floor_plans_to_hold_out(TRAIN, n, seed)
    assert summary["holdout"] == {"floor_plans": list(held), "seed": seed}
    assert summary["episodes"] == 3
    plans = Counter(load_trajectory(e["trajectory"]).floor_plan for e in summary["episodes_detail"])
    assert set(plans) <= set(held)
    key = TrainingSplit.of(ALFRED_ROOT, held).key()
    encoder = load_config(None, env={}).learner.encoder  # what the eval above learned with
    version = resolve(holdout_domain_store(PROJECT_CACHE, TrainingSplit.of(ALFRED_ROOT, held), encoder))
    assert version.manifest["inputs"]["options"]["held_out_floor_plans"] == list(held)
    assert any(PROJECT_CACHE.glob(f"parser-{key}-s0-*")), "the parser was not trained for the holdout"


@pytest.mark.parametrize(
    "extra", [["--data", str(TRAIN)], ["--through-stack"], ["--domains", "x"]], ids=["data", "stack", "domains"]
)
def test_holdout_eval_refuses_what_it_cannot_honour(extra):
    p = run_cli(["eval", "--holdout-floorplans", "2", *extra], 120)
    assert p.returncode == 2 and "takes no --data, --domains or --through-stack" in p.stderr, p.stderr[-1000:]


def test_eval_needs_data_or_a_holdout():
    p = run_cli(["eval"], 120)
    assert p.returncode == 2 and "--holdout-floorplans N" in p.stderr, p.stderr[-1000:]


def test_eval_without_domains_says_so_before_any_worker_starts(tmp_path):
    p = run_cli(["eval", "--data", str(VALID_SEEN), "--domains", str(tmp_path), "--workers", "2", "--limit", "2"], 300)
    assert p.returncode == 2 and "no domains to plan with" in p.stderr and "htnlift learn" in p.stderr, p.stderr[-1000:]
    assert "worker died" not in p.stderr

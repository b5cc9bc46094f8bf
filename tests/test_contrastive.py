"""The contrastive method encoder: positive pairs from the demonstrations alone, batches whose
negatives are nobody's positive, and a MiniLM fine-tuned with InfoNCE that is cached by its data
and options and brings a method's sentences closer to their own relevant steps."""

from __future__ import annotations

import shutil
from collections import defaultdict

import numpy as np
import pytest

from htnlift.common.alfred import find_trajectories
from htnlift.learner.contrastive import ContrastiveOptions, batches, contrastive_encoder, positive_pairs
from htnlift.learner.pipeline import LearnOptions, Stages, construct_all

from .alfred import ALFRED_ROOT, needs_alfred

pytestmark = needs_alfred


@pytest.fixture(scope="module")
def methods(tmp_path_factory):
    """The methods of three train demonstrations of each task type."""
    root = tmp_path_factory.mktemp("contrastive_train")
    per_type: dict[str, int] = defaultdict(int)
    for p in find_trajectories(ALFRED_ROOT / "json_2.1.0" / "train"):
        t = p.parent.parent.name.split("-")[0]
        if per_type[t] < 3:
            per_type[t] += 1
            d = root / f"d{sum(per_type.values()):03d}"
            d.mkdir()
            shutil.copy(p, d / "traj_data.json")
        if len(per_type) == 7 and all(v >= 3 for v in per_type.values()):
            break
    _o, _t, ms = construct_all(root, ALFRED_ROOT, root, LearnOptions(progress=False), Stages(False))
    return ms


def test_pairs_come_from_one_demonstration_and_never_from_its_task_type(methods):
    from htnlift.learner.sentences import sentence

    relevant_of = {sentence(m, "relevant").replace("_", " "): m.trajectory for m in methods}
    pairs = positive_pairs(methods, "both")
    assert pairs and len({(p.anchor, p.positive) for p in pairs}) == len(pairs)
    full = {sentence(m, "full").replace("_", " "): m.trajectory for m in methods}
    for p in pairs:
        assert p.key in relevant_of  # the key is a demonstration's own relevant steps
        if p.positive in full:  # annotators: two methods of one demonstration
            assert full[p.anchor] == full[p.positive] and p.anchor != p.positive
        else:  # variations: a sentence of a method and that method's relevant steps
            assert p.positive == p.key
    task_types = {m.task_type for m in methods}
    assert not any(t in p.anchor or t in p.positive for p in pairs for t in task_types)
    only = positive_pairs(methods, "variations")
    assert only and all(p.positive == p.key for p in only)
    with pytest.raises(ValueError, match="unknown positives"):
        positive_pairs(methods, "labels")


def test_a_batch_holds_one_pair_per_key_and_the_same_seed_the_same_batches(methods):
    pairs = positive_pairs(methods, "both")
    bs = batches(pairs, steps=20, batch_size=8, seed=3)
    assert len(bs) == 20 and all(len(b) == min(8, len({p.key for p in pairs})) for b in bs)
    assert all(len({p.key for p in b}) == len(b) for b in bs)
    assert bs == batches(pairs, steps=20, batch_size=8, seed=3) and bs != batches(pairs, 20, 8, seed=4)
    with pytest.raises(ValueError, match="at least two kinds"):
        batches([p for p in pairs if p.key == pairs[0].key], 1, 8)
    with pytest.raises(ValueError, match="no positive pairs"):
        batches([], 1, 8)


@pytest.mark.parametrize(
    "bad",
    [
        dict(temperature=0.0),
        dict(temperature=2.0),
        dict(steps=0),
        dict(steps=10**9),
        dict(batch_size=1),
        dict(positives="x"),
    ],
)
def test_options_out_of_range_are_refused(bad):
    with pytest.raises(ValueError):
        ContrastiveOptions(**bad)


def test_training_brings_sentences_to_their_own_steps_and_is_cached(methods, tmp_path):
    """A short real training (InfoNCE, in-batch negatives): afterwards each method's `full`
    sentence is nearer its own relevant steps, against the other demonstrations' steps, than
    MiniLM put it; the second call loads the cached model without training."""
    from htnlift.learner.sentences import sentence
    from htnlift.llm.client import minilm_encoder

    opts = ContrastiveOptions(steps=40, batch_size=8, max_tokens=96, learning_rate=5e-5)
    encode, where = contrastive_encoder(methods, tmp_path, opts, progress=False)
    assert (where / "trained.json").is_file() and where.parent == tmp_path
    full = [sentence(m, "full").replace("_", " ") for m in methods]
    rel = [sentence(m, "relevant").replace("_", " ") for m in methods]
    kinds = sorted(set(rel))
    own = np.array([kinds.index(r) for r in rel])

    def margin(enc) -> float:  # own steps' cosine minus the best other steps' cosine, on average
        sims = enc(full) @ enc(kinds).T
        other = np.where(np.arange(len(kinds))[None, :] == own[:, None], -np.inf, sims).max(axis=1)
        return float(np.mean(sims[np.arange(len(full)), own] - other))

    assert margin(encode) > margin(minilm_encoder) + 0.05
    stamp = (where / "trained.json").stat().st_mtime_ns
    again, where_again = contrastive_encoder(methods, tmp_path, opts, progress=False)
    assert where_again == where and (where / "trained.json").stat().st_mtime_ns == stamp
    assert np.allclose(again(full[:3]), encode(full[:3]), atol=1e-5)
    vecs = encode(full[:5])
    assert vecs.shape == (5, 384) and np.allclose(np.linalg.norm(vecs, axis=1), 1, atol=1e-4)

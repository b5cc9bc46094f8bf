"""The contrastive method encoder: positive pairs from the demonstrations alone, batches whose
negatives are nobody's positive, and a MiniLM fine-tuned with InfoNCE that is cached by its data
and options and brings a method's sentences closer to their own relevant steps."""

from __future__ import annotations

from collections import Counter, defaultdict

import numpy as np
import pytest

from htnlift.learner.contrastive import ContrastiveOptions, batches, capped, contrastive_encoder, positive_pairs
from htnlift.learner.pipeline import LearnOptions, Stages, construct_all

from .alfred import ALFRED_ROOT, copy_train_sample, needs_alfred
from .helpers import run_cli

pytestmark = needs_alfred


@pytest.fixture(scope="module")
def methods(tmp_path_factory):
    """The methods of three train demonstrations of each task type."""
    root = copy_train_sample(tmp_path_factory.mktemp("contrastive_train"), 3)
    _o, _t, ms = construct_all(root, ALFRED_ROOT, root, LearnOptions(progress=False), Stages(False))
    return ms


def test_pairs_come_from_one_demonstration_and_never_from_its_task_type(methods):
    from htnlift.learner.sentences import sentence

    relevant_of = {sentence(m, "relevant").replace("_", " "): m.trajectory for m in methods}
    pairs = positive_pairs(methods)
    assert pairs and len({(p.anchor, p.positive) for p in pairs}) == len(pairs)
    assert {p.kind for p in pairs} == {"steps", "variations", "annotators"}
    full: dict[str, set[str]] = defaultdict(set)  # two demonstrations can read alike
    for m in methods:
        full[sentence(m, "full").replace("_", " ")].add(m.trajectory)
    for p in pairs:
        assert p.key in relevant_of  # the key is a demonstration's own relevant steps
        if p.kind == "annotators":  # two methods of one demonstration
            assert full[p.anchor] & full[p.positive] and p.anchor != p.positive
        elif p.kind == "variations":  # a sentence of a method and that method's relevant steps
            assert p.positive == p.key
        else:  # its own steps, one left out
            left = p.anchor.split(" ")
            assert p.anchor == p.key and any(
                p.positive.split(" ") == left[:i] + left[i + 1 :] for i in range(len(left))
            )
    task_types = {m.task_type for m in methods}
    assert not any(t in p.anchor or t in p.positive for p in pairs for t in task_types)
    only = positive_pairs(methods, "variations")
    assert only and all(p.positive == p.key and p.kind == "variations" for p in only)
    assert {p.kind for p in positive_pairs(methods, "steps,annotators")} == {"steps", "annotators"}
    for bad in ("labels", "", "steps,labels"):
        with pytest.raises(ValueError, match="unknown positives"):
            positive_pairs(methods, bad)


def test_a_batch_holds_one_pair_per_key_and_the_same_seed_the_same_batches(methods):
    pairs = positive_pairs(methods)
    bs = batches(pairs, steps=20, batch_size=8, seed=3)
    assert len(bs) == 20 and all(2 <= len(b) <= 8 for b in bs)
    assert all(len({p.key for p in b}) == len(b) for b in bs)
    for b in bs:  # two keys one step apart (one is the other's positive) are never negatives
        keys = {p.key for p in b}
        for k in keys:
            parts = k.split(" ")
            assert not keys & {" ".join(parts[:i] + parts[i + 1 :]) for i in range(len(parts))}
    kept = capped(pairs, 2, seed=1)
    per_group = Counter((p.key, p.kind) for p in kept)
    assert max(per_group.values()) == 2 and set(per_group) == {(p.key, p.kind) for p in pairs}
    assert kept == capped(pairs, 2, seed=1) and set(kept) <= set(pairs)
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
        dict(heads=0),
        dict(max_pairs=0),
    ],
)
def test_options_out_of_range_are_refused(bad):
    with pytest.raises(ValueError):
        ContrastiveOptions(**bad)


def test_training_brings_sentences_to_their_own_steps_and_is_cached(methods, tmp_path):
    """A short real training (InfoNCE, in-batch negatives): afterwards each method's `full`
    sentence is nearer its own relevant steps, against the other demonstrations' steps, than
    MiniLM put it (the untrained pooling is MiniLM exactly); the second call loads the cached
    model without training."""
    from htnlift.learner.sentences import sentence
    from htnlift.llm.client import minilm_encoder

    opts = ContrastiveOptions(steps=200, batch_size=16, max_tokens=96)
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


def test_the_untrained_pooling_is_minilm_and_a_bad_saved_pooling_is_refused(tmp_path):
    import torch

    from htnlift.llm.client import minilm_encoder
    from htnlift.llm.method_encoder import Pooling, token_states

    texts = ["PickupObject A HeatObject A B PutObject A C", "put Apple CounterTop", "x"]
    with torch.no_grad():
        ours = Pooling()(token_states(texts, 128)).numpy()
    assert np.allclose(ours, minilm_encoder(texts), atol=2e-3)
    np.savez(tmp_path / "pooling.npz", score=np.zeros(3), linear=np.eye(3))
    with pytest.raises(ValueError, match="not a trained pooling"):
        Pooling.load(tmp_path / "pooling.npz")


def test_learn_with_the_contrastive_encoder_writes_domains_and_keeps_its_options(methods, tmp_path):
    """`htnlift learn --encoder contrastive` end to end on a small split: the encoder is trained,
    its options recorded with the version, and the domains written."""
    import json
    import shutil as sh

    from htnlift.learner.pipeline import learn

    data = tmp_path / "data"
    for i, m in enumerate(sorted({m.trajectory for m in methods})):
        (data / f"t{i:03d}").mkdir(parents=True)
        sh.copy(m, data / f"t{i:03d}" / "traj_data.json")
    opts = LearnOptions(progress=False, encoder="contrastive", contrastive=ContrastiveOptions(steps=30, batch_size=8))
    summary, version = learn(data, tmp_path / "domains", ALFRED_ROOT, tmp_path / "cache", opts)
    assert list((tmp_path / "cache").glob("method-encoder-*/trained.json"))
    assert len(list(version.directory.glob("*.hddl"))) == len(summary["domains"]) > 0
    assert version.manifest["inputs"]["options"]["contrastive"]["steps"] == 30
    assert json.loads(json.dumps(summary["options"]))["encoder"] == "contrastive"
    # the end-to-end report's unified hierarchy reads the merge's output back from the version
    from htnlift.evaluation.bench_encoders import _hierarchy_lines, common_methods, shared_bodies

    domains = common_methods(version.directory)
    assert set(domains) == set(version.manifest["domains"])
    assert sum(len(d["commons"]) for d in domains.values()) == summary["common_methods"]
    for body, where in shared_bodies(domains).items():
        assert len(where) > 1 and body in domains[where[0]]["commons"].values()
    table = [line for line in _hierarchy_lines("contrastive", domains) if line.startswith("| ")]
    assert len(table) == 2 + sum(max(1, len(d["commons"])) for d in domains.values())


def test_the_end_to_end_verdict_keeps_tfidf_unless_the_contrastive_domains_are_as_good_everywhere():
    from htnlift.evaluation.bench_encoders import verdict

    def result(plans, gt, noisy):
        return {
            "plan_eval": {"success_rate": plans},
            "eval": {"gt": {"success_rate": gt}, "noisy": {"success_rate": noisy}},
        }

    assert verdict({"tfidf": result(0.99, 0.83, 0.73), "contrastive": result(0.99, 0.83, 0.73)})[0] == "contrastive"
    choice, why = verdict({"tfidf": result(0.99, 0.83, 0.73), "contrastive": result(0.995, 0.85, 0.72)})
    assert choice == "tfidf" and "noisy task success 72.0% < 73.0%" in why
    choice, why = verdict({"tfidf": result(0.99, 0.83, 0.73), "contrastive": result(0.98, 0.9, 0.8)})
    assert choice == "tfidf" and why.endswith("plan-eval 98.0% < 99.0%")


def test_the_end_to_end_bench_refuses_an_episode_count_below_one_before_any_work(tmp_path):
    out = tmp_path / "encoders.md"
    p = run_cli(["bench", "encoders", "--episodes", "0", "--out", str(out)], 60)
    assert p.returncode == 2 and "--episodes of at least 1 (got 0)" in p.stderr, p.stderr
    assert not out.exists()


def test_the_learner_bench_rows_give_the_dissertations_figures_and_no_degenerate_dbscan(methods, tmp_path):
    from htnlift.evaluation.bench_learner import HEADER, _dbscan_row, _Encoded, _row, projection_png

    truth = [m.task_type for m in methods]
    enc = _Encoded(methods, truth, tmp_path)
    row = _row("k-means, full, minilm", enc.km("full", "minilm"), "kmeans")
    assert row.endswith("| 0.13 / 2.34 / 213.77 |") and row.count("|") == HEADER[0].count("|")
    dbscan = _dbscan_row(enc, "relevant", "tfidf")  # a few repeated sentences: single points or no clusters
    assert "| 1.000 | 0.000 |" not in dbscan and dbscan.endswith("| 0.05 / 1.08 / 7.1 |")
    assert dbscan.count("|") == HEADER[0].count("|")
    png = tmp_path / "clusters.png"
    projection_png([(enc.X("full", "minilm"), "a"), (enc.X("relevant", "tfidf"), "b")], truth, png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_learners_encoder_is_configuration_and_keys_the_holdouts_domains(tmp_path):
    from htnlift.common.alfred.training import TrainingSplit
    from htnlift.common.config import ConfigError, load_config
    from htnlift.evaluation.episode_tools import holdout_domain_store

    assert load_config(env={}).learner.encoder == "contrastive"  # docs/encoders.md: at least as good end to end
    assert load_config(env={"HTNLIFT_LEARNER__ENCODER": "tfidf"}).learner.encoder == "tfidf"
    with pytest.raises(ConfigError, match="learner.encoder"):
        load_config(env={"HTNLIFT_LEARNER__ENCODER": "embed"})  # needs an endpoint: not a learner's own
    split = TrainingSplit.of(ALFRED_ROOT, ["FloorPlan1"])
    tfidf, contrastive = (holdout_domain_store(tmp_path, split, e) for e in ("tfidf", "contrastive"))
    assert contrastive != tfidf and tfidf.name.startswith(split.key())

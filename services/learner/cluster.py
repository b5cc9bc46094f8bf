"""Clustering methods (dissertation 4.7.1, 5.1): sentences embedded by an encoder, clustered
by k-means or DBSCAN, scored with the dissertation's internal metrics and the external ones
it lacked (ARI, NMI, purity against the true task type, which clustering never sees)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from sklearn.cluster import DBSCAN, KMeans
from sklearn.feature_extraction.text import TfidfVectorizer
from sklearn.metrics import (
    adjusted_rand_score,
    calinski_harabasz_score,
    davies_bouldin_score,
    normalized_mutual_info_score,
    silhouette_score,
)

from ..llm.client import minilm_encoder as minilm_encoder  # the MiniLM encoder clustering offers

ENCODERS = ("tfidf", "minilm", "embed", "contrastive")


def tfidf_encoder(sentences: Sequence[str], max_features: int = 5000) -> np.ndarray:
    """TF-IDF over 1-3-grams of the sentence's tokens (actions are tokens), L2-normalized. Fit on
    the distinct sentences; the vocabulary is capped (the `full` variation has 10^5 n-grams)."""
    uniq = sorted(set(sentences))
    index = {s: i for i, s in enumerate(uniq)}
    vec = TfidfVectorizer(ngram_range=(1, 3), token_pattern=r"\S+", sublinear_tf=True, max_features=max_features)
    vectors = vec.fit_transform(uniq).toarray().astype(np.float32)
    return vectors[[index[s] for s in sentences]]


def embed(sentences: Sequence[str], encoder: Callable[[Sequence[str]], np.ndarray]) -> np.ndarray:
    """Embed the distinct sentences once and spread the vectors back (most methods share one)."""
    uniq = sorted(set(sentences))
    index = {s: i for i, s in enumerate(uniq)}
    vectors = encoder(uniq)
    return vectors[[index[s] for s in sentences]]


def kmeans(X: np.ndarray, k: int, seed: int) -> np.ndarray:
    return KMeans(n_clusters=k, n_init=10, random_state=seed).fit_predict(X)


def dbscan(X: np.ndarray, eps: float, min_samples: int = 20) -> np.ndarray:
    """DBSCAN on the distinct vectors weighted by how many methods share each: the same
    clustering, without neighbourhoods of thousands of identical points."""
    uniq, inverse, counts = np.unique(X, axis=0, return_inverse=True, return_counts=True)
    labels = DBSCAN(eps=eps, min_samples=min_samples).fit_predict(uniq, sample_weight=counts)
    return labels[inverse.ravel()]


def purity(truth: Sequence[str], labels: np.ndarray) -> float:
    truth = np.asarray(truth)
    return sum(Counter(truth[labels == c]).most_common(1)[0][1] for c in set(labels)) / len(truth)


@dataclass
class ClusterScores:
    silhouette: float
    davies_bouldin: float
    calinski_harabasz: float
    ari: float
    nmi: float
    purity: float
    clusters: int
    noise: int = 0  # DBSCAN's unclustered points

    def as_dict(self) -> dict:
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in vars(self).items()}


def scores(X: np.ndarray, labels: np.ndarray, truth: Sequence[str], seed: int = 0, sample: int = 6000) -> ClusterScores:
    """Internal metrics on a fixed sample (silhouette is quadratic), external on all."""
    core = labels >= 0
    n_clusters = len(set(labels[core]))
    if n_clusters < 2:
        sil = db = ch = float("nan")
    else:
        rng = np.random.default_rng(seed)
        idx = np.flatnonzero(core)
        idx = rng.choice(idx, size=min(sample, len(idx)), replace=False)
        sil = float(silhouette_score(X[idx], labels[idx])) if len(set(labels[idx])) > 1 else float("nan")
        db = float(davies_bouldin_score(X[idx], labels[idx]))
        ch = float(calinski_harabasz_score(X[idx], labels[idx]))
    return ClusterScores(
        sil,
        db,
        ch,
        float(adjusted_rand_score(truth, labels)),
        float(normalized_mutual_info_score(truth, labels)),
        purity(truth, labels),
        n_clusters,
        int((~core).sum()),
    )


def cluster_task_types(labels: np.ndarray, truth: Sequence[str]) -> dict[int, dict]:
    """How each cluster maps to task types: its majority and the full counts."""
    truth = np.asarray(truth)
    out = {}
    for c in sorted(set(int(x) for x in labels)):
        counts = Counter(truth[labels == c])
        top, n = counts.most_common(1)[0]
        out[c] = {
            "task_type": top,
            "size": int(sum(counts.values())),
            "share": round(n / sum(counts.values()), 4),
            "counts": dict(counts.most_common()),
        }
    return out

"""The learned parser on disk, in formats that hold data and never code: JSON for vocabularies,
parameters and values, safetensors for every array and the goal encoder's weights. (A pickle
would run whatever code its writer put in it, for whoever can write the cache directory.)

    <dir>/model.json           everything but arrays, and the sha256 of arrays.safetensors
    <dir>/arrays.safetensors   idf vectors, coefficients, intercepts (numpy)
    <dir>/encoder.safetensors  the goal encoder's weights (torch), when it has one

A directory is written whole under a temporary name and renamed into place (files fsynced);
one whose hashes do not match, or that cannot be read, is reported as corrupt so the caller
trains again."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np

from .parser_model import ConstantField, FieldModels, LearnedParserModel

FORMAT = 1
MODEL = "model.json"
ARRAYS = "arrays.safetensors"
ENCODER = "encoder.safetensors"
VECTORIZER_PARAMS = ("analyzer", "ngram_range", "sublinear_tf", "min_df", "lowercase", "norm", "smooth_idf", "use_idf")


class CorruptParser(ValueError):
    pass


def _sha(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save_parser(model, directory: Path) -> None:
    from safetensors.numpy import save_file

    directory = Path(directory)
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = directory.with_name(f".{directory.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        arrays: dict[str, np.ndarray] = {}
        inputs = {}
        for name, fm in model.by_inputs.items():
            vecs = {}
            for k, vec in fm.vectorizers.items():
                params = vec.get_params()
                vecs[k] = {
                    "params": {p: params[p] for p in VECTORIZER_PARAMS},
                    "vocabulary": {t: int(i) for t, i in vec.vocabulary_.items()},
                }
                arrays[f"{name}/{k}/idf"] = np.ascontiguousarray(vec.idf_, dtype=np.float64)
            clfs = {}
            for f, c in fm.classifiers.items():
                classes = [str(x) for x in c.classes_]
                if hasattr(c, "coef_"):
                    clfs[f] = {"kind": "logistic", "classes": classes}
                    arrays[f"{name}/{f}/coef"] = np.ascontiguousarray(c.coef_, dtype=np.float64)
                    arrays[f"{name}/{f}/intercept"] = np.ascontiguousarray(c.intercept_, dtype=np.float64)
                else:
                    clfs[f] = {"kind": "constant", "classes": classes}
            inputs[name] = {
                "use_steps": fm.use_steps,
                "step_structure": fm.step_structure,
                "vectorizers": vecs,
                "classifiers": clfs,
            }
        save_file(arrays, str(tmp / ARRAYS))
        meta = {
            "format": FORMAT,
            "data_hash": model.data_hash,
            "seed": model.seed,
            "vocabulary": sorted(model.vocabulary),
            "count_ratios": {f: list(r) for f, r in model.count_ratios.items()},
            "inputs": inputs,
            "files": {ARRAYS: _sha(tmp / ARRAYS)},
        }
        enc = model.goal_encoder
        if enc is not None:
            from safetensors.torch import save_file as save_tensors

            save_tensors({k: v.contiguous() for k, v in enc.state.items()}, str(tmp / ENCODER))
            meta["encoder"] = {
                "values": {f: list(v) for f, v in enc.values.items()},
                "max_length": enc.max_length,
                "finetuned": enc.finetuned,
            }
            meta["files"][ENCODER] = _sha(tmp / ENCODER)
        (tmp / MODEL).write_text(json.dumps(meta))
        for p in tmp.iterdir():
            with open(p, "rb") as f:
                os.fsync(f.fileno())
        if directory.exists():
            shutil.rmtree(directory)
        os.replace(tmp, directory)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def load_parser(directory: Path) -> LearnedParserModel:
    """The model saved by save_parser; CorruptParser when anything is missing, altered or malformed."""
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    directory = Path(directory)
    try:
        meta = json.loads((directory / MODEL).read_text())
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise CorruptParser(f"{directory / MODEL}: not format {FORMAT}")
        for name, digest in meta["files"].items():
            if name not in (ARRAYS, ENCODER) or _sha(directory / name) != digest:
                raise CorruptParser(f"{directory / name} does not match its sha256")
        arrays = load_file(str(directory / ARRAYS))
        by_inputs = {}
        for name, spec in meta["inputs"].items():
            vectorizers = {k: _vectorizer(v, arrays[f"{name}/{k}/idf"]) for k, v in spec["vectorizers"].items()}
            classifiers = {}
            for f, c in spec["classifiers"].items():
                if c["kind"] == "constant":
                    classifiers[f] = ConstantField(c["classes"][0])
                else:
                    coef, intercept = arrays[f"{name}/{f}/coef"], arrays[f"{name}/{f}/intercept"]
                    classifiers[f] = _logistic(c["classes"], coef, intercept)
            by_inputs[name] = FieldModels(spec["use_steps"], vectorizers, classifiers, spec["step_structure"])
        encoder = None
        if "encoder" in meta:
            from safetensors.torch import load_file as load_tensors

            from .goal_encoder import GoalEncoder

            e = meta["encoder"]
            encoder = GoalEncoder(
                {f: tuple(v) for f, v in e["values"].items()},
                load_tensors(str(directory / ENCODER)),
                e["max_length"],
                bool(e["finetuned"]),
            )
        return LearnedParserModel(
            meta["data_hash"],
            int(meta["seed"]),
            by_inputs,
            frozenset(meta["vocabulary"]),
            {f: tuple(r) for f, r in meta["count_ratios"].items()},
            encoder,
        )
    except CorruptParser:
        raise
    except (OSError, ValueError, KeyError, TypeError, IndexError, SafetensorError) as exc:
        raise CorruptParser(f"{directory}: {type(exc).__name__}: {exc}") from None


def _vectorizer(spec: dict, idf: np.ndarray):
    from sklearn.feature_extraction.text import TfidfVectorizer

    params = dict(spec["params"])
    params["ngram_range"] = tuple(params["ngram_range"])
    vocabulary = spec["vocabulary"]
    if len(idf) != len(vocabulary):
        raise CorruptParser(f"an idf of {len(idf)} for a vocabulary of {len(vocabulary)}")
    vec = TfidfVectorizer(**params, vocabulary=vocabulary)
    vec.idf_ = idf
    return vec


def _logistic(classes: list[str], coef: np.ndarray, intercept: np.ndarray):
    from sklearn.linear_model import LogisticRegression

    if coef.ndim != 2 or intercept.shape != (coef.shape[0],):
        raise CorruptParser(f"coefficients of shape {coef.shape} with intercepts of {intercept.shape}")
    clf = LogisticRegression()
    clf.classes_ = np.array(classes)
    clf.coef_, clf.intercept_ = coef, intercept
    clf.n_features_in_ = coef.shape[1]
    return clf

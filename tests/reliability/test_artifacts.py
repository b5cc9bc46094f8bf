"""Durable, verified artifacts. The domain store: a writer SIGKILLed at any moment of a version
write leaves a store that reads as its last good version, and the next writer cleans up after
it; two writers at once get two versions; a file that no longer matches its hash, a LATEST
naming nothing, a manifest naming a path out of its version, are refused or fall back to the
last version that verifies. The learned parser's cache holds no code (JSON and safetensors),
reads back identical, and a truncated or altered one is reported corrupt (so it is rebuilt)."""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import random
import shutil
import signal
import time
from pathlib import Path

import pytest

from htnlift.common.domain_store import LATEST, DomainStoreError, resolve, write_version
from htnlift.common.json_cache import read_json_cache, write_json_cache

from ..alfred import needs_alfred
from ..helpers import PROJECT_CACHE, ensure_trained_parser


def _files(tag: str, mb: int = 0) -> dict[str, str]:
    big = "x" * (mb * 1024 * 1024)
    return {"a.hddl": f"(define (domain {tag}))", "b.json": json.dumps({"tag": tag, "pad": big})}


def _write(store: str, tag: str, mb: int) -> None:
    write_version(Path(store), _files(tag, mb), {"domains": {"t": {"files": ["a.hddl"]}}})


def test_a_writer_killed_at_any_moment_leaves_the_last_good_version(tmp_path, measured):
    store = tmp_path / "store"
    _write(str(store), "good", 0)
    ctx = multiprocessing.get_context("spawn")
    rng = random.Random(7)
    t = time.perf_counter()
    whole = ctx.Process(target=_write, args=(str(store), "whole", 30))
    whole.start()
    whole.join()
    full_s = time.perf_counter() - t  # a writer's whole life, start to LATEST
    versions = set()
    for i in range(16):
        proc = ctx.Process(target=_write, args=(str(store), f"w{i}", 30))
        proc.start()
        time.sleep(rng.uniform(0.0, 1.2 * full_s))  # anywhere from before the first byte to after LATEST
        os.kill(proc.pid, signal.SIGKILL)
        proc.join()
        v = resolve(store)  # verifies every hash: a torn version would fail here
        assert json.loads((v.directory / "b.json").read_text())["tag"] in {"good", "whole"} | {
            f"w{j}" for j in range(i + 1)
        }
        versions.add(v.version)
    _write(str(store), "after", 0)  # the next writer removes what the killed ones left
    leftovers = [p.name for p in [*store.iterdir(), *(store / "versions").iterdir()] if ".tmp-" in p.name]
    assert leftovers == [] and resolve(store).manifest["files"]
    measured(
        f"a learner writing a 30 MB version (a {full_s:.1f} s write) SIGKILLed 16 times at random moments",
        f"the store verified after every kill ({len(versions)} distinct versions in force); leftovers removed by the next writer",
    )


def test_two_writers_at_once_get_two_versions(tmp_path, measured):
    store = tmp_path / "store"
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_write, args=(str(store), f"p{i}", 5)) for i in range(4)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    names = sorted(d.name for d in (store / "versions").iterdir())
    assert names == ["v0001", "v0002", "v0003", "v0004"]
    tags = {json.loads((store / "versions" / n / "b.json").read_text())["tag"] for n in names}
    assert tags == {"p0", "p1", "p2", "p3"}
    measured("4 concurrent writers of one store", "4 distinct versions, each whole")


def test_a_tampered_or_misnamed_version_falls_back_or_is_refused(tmp_path, measured):
    store = tmp_path / "store"
    _write(str(store), "one", 0)
    two = resolve(write_version(store, _files("two"), {"domains": {"t": {"files": ["a.hddl"]}}}).directory)
    assert resolve(store).version == "v0002"
    (two.directory / "a.hddl").write_text("(define (domain evil))")
    with pytest.raises(DomainStoreError, match="sha256"):
        resolve(two.directory)
    assert resolve(store).version == "v0001"  # the last version that verifies
    (store / LATEST).write_text("../../../etc\n")
    assert resolve(store).version == "v0001"
    evil = tmp_path / "evil"
    shutil.copytree(store / "versions" / "v0001", evil)
    m = json.loads((evil / "manifest.json").read_text())
    m["domains"]["t"]["files"] = ["../../../../etc/passwd"]
    (evil / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DomainStoreError, match="not a file here"):
        resolve(evil)
    with pytest.raises(DomainStoreError, match="plain file name"):
        write_version(store, {"../x": "y"}, {})
    measured(
        "a domain file altered after writing; LATEST naming ../../../etc; a manifest naming ../../etc/passwd",
        "hash mismatch refused, fell back to the last good version; traversal refused",
    )


def test_an_unhashed_domain_file_or_a_symlink_in_a_version_is_refused(tmp_path, measured):
    """Issue 37, finding 10: a domain file the manifest does not hash was loaded unverified, and
    a symlink in a version was followed, so GetDomains returned any file the learner could read."""
    store = tmp_path / "store"
    _write(str(store), "one", 0)
    good = store / "versions" / "v0001"
    secret = tmp_path / "secret.txt"
    secret.write_text("(define (domain secret))")

    def variant(name: str, change) -> Path:
        d = tmp_path / name / "versions" / "v0001"
        shutil.copytree(good, d)
        m = json.loads((d / "manifest.json").read_text())
        change(d, m)
        (d / "manifest.json").write_text(json.dumps(m))
        return d

    def unlisted(d, m):  # a domain file with no hash
        (d / "extra.hddl").write_text("(define (domain extra))")
        m["domains"]["t"]["files"].append("extra.hddl")

    def linked_domain(d, m):  # a listed domain file replaced by a link, its hash the target's
        (d / "a.hddl").unlink()
        (d / "a.hddl").symlink_to(secret)
        m["files"]["a.hddl"] = hashlib.sha256(secret.read_bytes()).hexdigest()

    def linked_extra(d, m):  # a hashed file that is a link
        (d / "c.json").symlink_to(secret)
        m["files"]["c.json"] = hashlib.sha256(secret.read_bytes()).hexdigest()

    def no_hashes(d, m):
        del m["files"]

    for change, match in [(unlisted, "no sha256"), (linked_domain, "symlink"), (linked_extra, "symlink"),
                          (no_hashes, "no sha256")]:  # fmt: skip
        with pytest.raises(DomainStoreError, match=match):
            resolve(variant(change.__name__, change))
    manifest_link = tmp_path / "mlink" / "versions" / "v0001"
    shutil.copytree(good, manifest_link)
    (manifest_link / "manifest.json").unlink()
    (manifest_link / "manifest.json").symlink_to(good / "manifest.json")
    with pytest.raises(DomainStoreError, match="symlink"):
        resolve(manifest_link)
    assert resolve(store).version == "v0001"  # the honest version still reads
    measured(
        "a version with a domain file the manifest does not hash; a symlinked domain, hashed file or manifest",
        "each refused (DomainStoreError); the honest version reads",
    )


def test_json_caches_that_are_truncated_or_wrong_read_as_absent(tmp_path, measured):
    path = tmp_path / "prior.json"
    write_json_cache(path, {"Apple": {"CounterTop": 3}})
    assert read_json_cache(path) == {"Apple": {"CounterTop": 3}}
    path.write_text(path.read_text()[:7])
    assert read_json_cache(path) is None
    path.write_text("[1, 2]")
    assert read_json_cache(path) is None
    path.write_bytes(b"\x80\x04\x95")  # a pickle's opening bytes
    assert read_json_cache(path) is None
    measured("JSON caches truncated, of the wrong shape, or a pickle", "read as absent: derived again")


def _cached_parser() -> Path:
    ensure_trained_parser()  # trained once into the shared cache (minutes on a fresh clone), as the llm tests need
    found = sorted(p for p in PROJECT_CACHE.glob("parser-*") if (p / "model.json").is_file())
    assert found, f"no parser cache in the safe format under {PROJECT_CACHE}"
    return found[-1]


@needs_alfred
@pytest.mark.timeout(1200)  # a fresh clone trains the parser here first
def test_the_parser_cache_holds_no_code_and_reads_back_identical(tmp_path):
    from htnlift.llm.parser_store import load_parser, save_parser

    src = _cached_parser()
    assert {p.name for p in src.iterdir()} <= {"model.json", "arrays.safetensors", "encoder.safetensors"}
    model = load_parser(src)
    save_parser(model, tmp_path / "copy")
    again = load_parser(tmp_path / "copy")
    goals = ["Put a washed apple in the fridge.", "look at a book under the lamp"]
    for steps in (False, True):
        assert model.probabilities(goals, [[], ["go to the desk"]], steps) == again.probabilities(
            goals, [[], ["go to the desk"]], steps
        )


@needs_alfred
@pytest.mark.timeout(1200)
@pytest.mark.parametrize("damage", ["truncate_arrays", "alter_encoder", "pickle_as_model", "drop_file"])
def test_a_damaged_parser_cache_is_reported_corrupt(tmp_path, damage, measured):
    from htnlift.llm.parser_store import CorruptParser, load_parser

    d = tmp_path / "parser"
    shutil.copytree(_cached_parser(), d)
    if damage == "truncate_arrays":
        with open(d / "arrays.safetensors", "r+b") as f:
            f.truncate(1000)
    elif damage == "alter_encoder":
        with open(d / "encoder.safetensors", "r+b") as f:
            f.seek(-8, os.SEEK_END)
            f.write(b"\x00" * 8)
    elif damage == "pickle_as_model":
        (d / "model.json").write_bytes(b"\x80\x04\x95\x10\x00\x00\x00\x00\x00\x00\x00\x8c\x02os\x94.")
    else:
        (d / "arrays.safetensors").unlink()
    with pytest.raises(CorruptParser):
        load_parser(d)
    measured(f"the learned parser's cache: {damage.replace('_', ' ')}", "CorruptParser: retrained, never unpickled")

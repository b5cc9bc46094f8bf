"""Domains written by hand for the planner's tests: methods by hand on the shared schema
(types, predicates, primitive actions of services/common/alfred/hddl.py)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from htnlift.common.alfred.hddl import domain_text

SIMPLE_TASKS = """
  (:task solve :parameters (?obj - thing ?parent - thing))
  (:task gotolocation :parameters (?to - thing))
  (:task pickupobject :parameters (?o - thing))
  (:task putobject :parameters (?o - thing ?r - thing))"""

SIMPLE_METHODS = """
  (:method goto :parameters (?from - thing ?to - thing) :task (gotolocation ?to)
    :precondition (and (at ?from)) :ordered-subtasks (and (navigate ?from ?to)))
  (:method pickup-closed :parameters (?o - thing ?r - thing) :task (pickupobject ?o)
    :precondition (and (in ?o ?r) (openable ?r) (not (is-open ?r)))
    :ordered-subtasks (and (open ?r) (pickup ?o ?r) (close ?r)))
  (:method pickup-plain :parameters (?o - thing ?r - thing) :task (pickupobject ?o)
    :precondition (and (in ?o ?r)) :ordered-subtasks (and (pickup ?o ?r)))
  (:method put-closed :parameters (?o - thing ?r - thing ?c - thing) :task (putobject ?o ?r)
    :precondition (and (openable ?r) (not (is-open ?r)) (in ?r ?c)) :ordered-subtasks (and (open ?r) (put ?o ?r ?c) (close ?r)))
  (:method put-plain :parameters (?o - thing ?r - thing ?c - thing) :task (putobject ?o ?r)
    :precondition (and (in ?r ?c)) :ordered-subtasks (and (put ?o ?r ?c)))
  (:method recipe0 :parameters (?obj - thing ?parent - thing ?src - thing) :task (solve ?obj ?parent)
    :precondition (and (in ?obj ?src))
    :ordered-subtasks (and (gotolocation ?src) (pickupobject ?obj) (gotolocation ?parent) (putobject ?obj ?parent)))"""

HEAT_TASKS = """
  (:task solve :parameters (?obj - thing ?parent - thing ?slice - thing))
  (:task gotolocation :parameters (?to - thing))
  (:task pickupobject :parameters (?o - thing))
  (:task putobject :parameters (?o - thing ?r - thing))
  (:task heatobject :parameters (?o - thing))
  (:task sliceobject :parameters (?o - thing))"""

HEAT_METHODS = (
    SIMPLE_METHODS.replace("(:method recipe0", "(:method unused-simple").replace(
        "(solve ?obj ?parent)", "(solve ?obj ?parent ?obj)"
    )
    + """
  (:method heat :parameters (?o - thing ?m - microwave ?c - thing) :task (heatobject ?o)
    :precondition (and (in ?m ?c)) :ordered-subtasks (and (open ?m) (put ?o ?m ?c) (close ?m) (heat-on ?m ?o) (toggle-off ?m) (open ?m) (pickup ?o ?m) (close ?m)))
  (:method slice-it :parameters (?o - thing ?r - thing ?k - knife) :task (sliceobject ?o)
    :precondition (and (in ?o ?r)) :ordered-subtasks (and (slice ?o ?r ?k)))
  (:method heat-recipe :parameters (?obj - thing ?parent - thing ?slice - thing ?src - thing ?m - microwave)
    :task (solve ?obj ?parent ?slice) :precondition (and (in ?obj ?src))
    :ordered-subtasks (and (gotolocation ?src) (pickupobject ?obj) (gotolocation ?m) (heatobject ?obj)
                           (gotolocation ?parent) (putobject ?obj ?parent)))
  (:method heat-sliced-recipe :parameters (?obj - thing ?parent - thing ?slice - thing ?src - thing ?k - knife
                                           ?ksrc - thing ?m - microwave ?r - thing)
    :task (solve ?obj ?parent ?slice) :precondition (and (in ?obj ?src) (in ?k ?ksrc) (slice-of ?slice ?obj))
    :ordered-subtasks (and (gotolocation ?ksrc) (pickupobject ?k) (gotolocation ?src) (sliceobject ?obj)
                           (gotolocation ?src) (putobject ?k ?src) (pickup-slice ?slice ?obj ?src) (gotolocation ?m)
                           (heatobject ?slice) (gotolocation ?parent) (putobject ?slice ?parent)))"""
)

# Unsolvable and recursive: a depth-bounded search never ends. For the timeout tests.
HARD_TASKS = """
  (:task solve :parameters (?obj - thing ?parent - thing))
  (:task wander :parameters (?o - thing))"""
HARD_METHODS = """
  (:method loop :parameters (?obj - thing ?parent - thing ?x - thing ?y - thing) :task (solve ?obj ?parent)
    :ordered-subtasks (and (wander ?x) (wander ?y) (solve ?obj ?parent)))
  (:method w1 :parameters (?o - thing ?from - thing) :task (wander ?o) :precondition (and (at ?from))
    :ordered-subtasks (and (navigate ?from ?o) (wander ?o)))
  (:method w2 :parameters (?o - thing ?from - thing) :task (wander ?o) :precondition (and (at ?from))
    :ordered-subtasks (and (navigate ?from ?o)))"""


def classes(ontology) -> list[str]:
    return sorted(ontology.world_classes)


def write_domains(root: Path, ontology, hard: bool = False, broken: bool = False) -> Path:
    """A domain version directory: pick_and_place_simple and pick_heat_then_place_in_recep."""
    root.mkdir(parents=True, exist_ok=True)
    files = {
        "pick_and_place_simple": domain_text("hand_simple", classes(ontology), SIMPLE_TASKS, SIMPLE_METHODS),
        "pick_heat_then_place_in_recep": domain_text("hand_heat", classes(ontology), HEAT_TASKS, HEAT_METHODS),
    }
    if hard:
        files["pick_cool_then_place_in_recep"] = domain_text("hand_hard", classes(ontology), HARD_TASKS, HARD_METHODS)
    if broken:
        files["pick_clean_then_place_in_recep"] = "(define (domain broken) (:requirements :hierarchy) (:task solve"
    for name, text in files.items():
        (root / f"{name}.hddl").write_text(text)
    hashes = {f"{k}.hddl": hashlib.sha256(text.encode()).hexdigest() for k, text in files.items()}
    (root / "manifest.json").write_text(
        json.dumps({"version": root.name, "domains": {k: {"files": [f"{k}.hddl"]} for k in files}, "files": hashes})
    )
    return root


def write_store_version(store: Path, ontology, hard: bool = False, broken: bool = False):
    """The same domains as a version of a real store (write_version: hashes, LATEST)."""
    import tempfile

    from htnlift.common.domain_store import write_version

    with tempfile.TemporaryDirectory() as tmp:
        src = write_domains(Path(tmp) / "v", ontology, hard=hard, broken=broken)
        manifest = json.loads((src / "manifest.json").read_text())
        files = {p.name: p.read_text() for p in src.glob("*.hddl")}
    manifest.pop("version")
    return write_version(store, files, manifest)

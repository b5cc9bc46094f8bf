"""The HDDL vocabulary of ALFRED shared by the learner (which writes domains) and the planner
(which builds problems for them): types, predicates, primitive actions whose preconditions and
effects follow ALFRED's rules, the compound tasks named after ALFRED's high-level actions, and
how each primitive is executed by the controller.

Every ALFRED class is a type under `thing`. Aries takes neither universal nor conditional
effects, so ALFRED's side effects are explicit primitives: toggling a microwave with food in it
is `heat-on`, closing a fridge with food in it is `cool-close`, running the faucet over a sink
basin with something in it is `clean-on`. Slicing cannot create objects in HDDL: slicing leaves
`(pieces-in ?o ?r)`, and the problem gives slice placeholders `(slice-of ?s ?o)` that
`pickup-slice` takes from there, opened if it opens (two for pick-two tasks). Turning something off needs only that
it is on: it always follows turning it on from the same place (a faucet from its basin). Going
to something in a receptacle (`navigate-into`) reaches the receptacle too: a pot in the fridge
is taken out by opening the fridge where the pot is. Putting into a receptacle needs the
receptacle's own container open too (`?c`: a pot in a closed fridge takes nothing).

Contract of a domain: a top task `solve` whose parameter names are roles among ROLES (the
roles any of its recipes use; a problem binds roles its goal does not use to `none`); a
domain's other method parameters typed by a class (e.g. `?b - sinkbasin`) are tools, and the
problem includes instances of those classes.
"""

from __future__ import annotations

from dataclasses import dataclass

ROLES = ("obj", "obj2", "parent", "mrecep", "toggle", "slice", "slice2")
TOP_TASK = "solve"

PREDICATES = """(:predicates
    (at ?t - thing)
    (in ?o - thing ?r - thing)
    (holding ?o - thing)
    (hand-empty)
    (pickupable ?o - thing)
    (accepts ?r - thing ?o - thing)
    (openable ?r - thing)
    (is-open ?r - thing)
    (toggleable ?t - thing)
    (is-on ?t - thing)
    (sliceable ?o - thing)
    (is-sliced ?o - thing)
    (slice-of ?s - thing ?o - thing)
    (pieces-in ?o - thing ?r - thing)
    (taken ?s - thing)
    (is-knife ?k - thing)
    (heater ?m - thing)
    (cooler ?f - thing)
    (basin ?b - thing)
    (faucet-of ?f - thing ?b - thing)
    (is-hot ?o - thing)
    (is-cold ?o - thing)
    (is-clean ?o - thing)
  )"""

ACTIONS = """(:action navigate
    :parameters (?from - thing ?to - thing)
    :precondition (and (at ?from))
    :effect (and (not (at ?from)) (at ?to)))
  (:action navigate-into
    :parameters (?from - thing ?to - thing ?c - thing)
    :precondition (and (at ?from) (in ?to ?c))
    :effect (and (not (at ?from)) (at ?to) (at ?c)))
  (:action pickup
    :parameters (?o - thing ?r - thing)
    :precondition (and (or (at ?r) (at ?o)) (in ?o ?r) (hand-empty) (pickupable ?o) (or (not (openable ?r)) (is-open ?r)))
    :effect (and (holding ?o) (not (hand-empty)) (not (in ?o ?r))))
  (:action put
    :parameters (?o - thing ?r - thing ?c - thing)
    :precondition (and (at ?r) (holding ?o) (accepts ?r ?o) (or (not (openable ?r)) (is-open ?r))
                       (in ?r ?c) (or (not (openable ?c)) (is-open ?c)))
    :effect (and (in ?o ?r) (hand-empty) (not (holding ?o))))
  (:action open
    :parameters (?r - thing)
    :precondition (and (at ?r) (openable ?r) (not (is-open ?r)))
    :effect (and (is-open ?r)))
  (:action close
    :parameters (?r - thing)
    :precondition (and (at ?r) (openable ?r) (is-open ?r))
    :effect (and (not (is-open ?r))))
  (:action toggle-on
    :parameters (?t - thing)
    :precondition (and (at ?t) (toggleable ?t) (not (is-on ?t)))
    :effect (and (is-on ?t)))
  (:action toggle-off
    :parameters (?t - thing)
    :precondition (and (is-on ?t))
    :effect (and (not (is-on ?t))))
  (:action slice
    :parameters (?o - thing ?r - thing ?k - thing)
    :precondition (and (or (at ?r) (at ?o)) (in ?o ?r) (or (not (openable ?r)) (is-open ?r)) (holding ?k) (is-knife ?k)
                       (sliceable ?o) (not (is-sliced ?o)))
    :effect (and (is-sliced ?o) (not (in ?o ?r)) (pieces-in ?o ?r)))
  (:action pickup-slice
    :parameters (?s - thing ?o - thing ?r - thing)
    :precondition (and (or (at ?r) (at ?s) (at ?o)) (pieces-in ?o ?r) (or (not (openable ?r)) (is-open ?r))
                       (slice-of ?s ?o) (hand-empty) (not (taken ?s)))
    :effect (and (holding ?s) (taken ?s) (not (hand-empty))))
  (:action heat-on
    :parameters (?m - thing ?o - thing)
    :precondition (and (at ?m) (heater ?m) (in ?o ?m) (not (is-open ?m)) (not (is-on ?m)))
    :effect (and (is-on ?m) (is-hot ?o)))
  (:action cool-close
    :parameters (?f - thing ?o - thing)
    :precondition (and (at ?f) (cooler ?f) (is-open ?f) (in ?o ?f))
    :effect (and (not (is-open ?f)) (is-cold ?o)))
  (:action clean-on
    :parameters (?f - thing ?b - thing ?o - thing)
    :precondition (and (at ?b) (basin ?b) (faucet-of ?f ?b) (in ?o ?b) (not (is-on ?f)))
    :effect (and (is-on ?f) (is-clean ?o)))"""

# What plays which part in ALFRED's state changes.
HEATERS = frozenset({"Microwave"})
COOLERS = frozenset({"Fridge"})
BASINS = frozenset({"SinkBasin"})
FAUCETS = frozenset({"Faucet"})
KNIVES = frozenset({"Knife", "ButterKnife"})
LAMPS = frozenset({"DeskLamp", "FloorLamp"})  # what a look-at task turns on

PRIMITIVE_NAMES = (
    "navigate",
    "navigate-into",
    "pickup",
    "put",
    "open",
    "close",
    "toggle-on",
    "toggle-off",
    "slice",
    "pickup-slice",
    "heat-on",
    "cool-close",
    "clean-on",
)
NONE = "none"  # the object unused roles are bound to


@dataclass(frozen=True)
class Execution:
    """How the controller executes a primitive: ALFRED's action and which arguments it acts on."""

    action: str  # GotoLocation, PickupObject, PutObject, OpenObject, ...
    target: int  # index of the argument acted on
    receptacle: int | None = None  # PutObject's receptacle


EXECUTION: dict[str, Execution] = {
    "navigate": Execution("GotoLocation", 1),
    "navigate-into": Execution("GotoLocation", 1),
    "pickup": Execution("PickupObject", 0),
    "put": Execution("PutObject", 0, 1),
    "open": Execution("OpenObject", 0),
    "close": Execution("CloseObject", 0),
    "toggle-on": Execution("ToggleObjectOn", 0),
    "toggle-off": Execution("ToggleObjectOff", 0),
    "slice": Execution("SliceObject", 0),
    "pickup-slice": Execution("PickupObject", 0),
    "heat-on": Execution("ToggleObjectOn", 0),
    "cool-close": Execution("CloseObject", 0),
    "clean-on": Execution("ToggleObjectOn", 0),
}

# ALFRED's high-level actions as compound tasks; the learner writes their methods.
COMPOUND_TASKS: dict[str, tuple[str, ...]] = {
    "GotoLocation": ("?to - thing",),
    "PickupObject": ("?o - thing",),
    "PutObject": ("?o - thing", "?r - thing"),
    "SliceObject": ("?o - thing",),
    "CleanObject": ("?o - thing",),
    "HeatObject": ("?o - thing",),
    "CoolObject": ("?o - thing",),
    "ToggleObject": ("?t - thing",),
}


def hddl_name(text: str) -> str:
    """A string as an HDDL identifier (lower case, letters, digits, '-' and '_')."""
    out = "".join(c.lower() if c.isalnum() else "_" for c in text).strip("_")
    return out if out and out[0].isalpha() else f"x_{out}"


def type_of(cls: str) -> str:
    """The HDDL type of an ALFRED class (HDDL is case-insensitive; readers lower-case)."""
    return cls.lower()


def types_block(classes: list[str]) -> str:
    return "(:types thing - object\n    " + " ".join(sorted({type_of(c) for c in classes})) + " - thing)"


def domain_text(name: str, classes: list[str], tasks: str, methods: str) -> str:
    return (
        f"(define (domain {hddl_name(name)})\n"
        f"  (:requirements :typing :hierarchy :negative-preconditions :disjunctive-preconditions :method-preconditions)\n"
        f"  {types_block(classes)}\n  {PREDICATES}\n{tasks}\n{methods}\n  {ACTIONS}\n)\n"
    )


@dataclass(frozen=True)
class PrimitiveEffects:
    """What a primitive action makes true and false, over its own parameter names."""

    params: tuple[str, ...]
    adds: tuple[tuple[str, tuple[str, ...]], ...]
    deletes: tuple[tuple[str, tuple[str, ...]], ...]

    def bound(self, args: tuple[str, ...]):
        """(adds, deletes) with the parameters replaced by args."""
        sub = dict(zip(self.params, args))

        def ground(facts):
            return tuple((p, tuple(sub.get(a, a) for a in xs)) for p, xs in facts)

        return ground(self.adds), ground(self.deletes)


def _atoms(text: str) -> list[list]:
    """The s-expression's lists as token lists, innermost first: a tiny reader for ACTIONS."""
    out: list[list] = []
    stack: list[list] = [[]]
    for tok in text.replace("(", " ( ").replace(")", " ) ").split():
        if tok == "(":
            stack.append([])
        elif tok == ")":
            done = stack.pop()
            stack[-1].append(done)
            out.append(done)
        else:
            stack[-1].append(tok)
    return out


def primitive_effects() -> dict[str, PrimitiveEffects]:
    """Each primitive's effects read from ACTIONS, so the learner's reasoning about what a step
    achieves has one source with the planner's."""
    effects: dict[str, PrimitiveEffects] = {}
    for form in _atoms(ACTIONS):
        if not form or form[0] != ":action":
            continue
        fields = dict(zip(form[2::2], form[3::2]))
        params = tuple(t for t in fields[":parameters"] if isinstance(t, str) and t.startswith("?"))
        adds, deletes = [], []
        for lit in fields[":effect"][1:]:  # (and lit...)
            if lit[0] == "not":
                deletes.append((lit[1][0], tuple(lit[1][1:])))
            else:
                adds.append((lit[0], tuple(lit[1:])))
        effects[form[1]] = PrimitiveEffects(params, tuple(adds), tuple(deletes))
    return effects

"""An in-process HTN planner for totally ordered domains like the learned ones: depth-first
forward decomposition (SHOP-style) over ground facts.

Method and action parameters are bound by joining their preconditions' positive atoms with the
state; a parameter nothing binds yet stays open and is bound where a later primitive's
preconditions bind it (the receptacle a knife is put down on). Goals are checked when the task
network is empty. The search checks its deadline every few hundred expansions, in the binding
loops too, and stops there; it runs in a worker process (workers.py) that is killed should it
not, behind the in-process backend (inprocess.py). Measured beside Aries in docs/planner.md; it
must agree with Aries on every benchmark problem (tests). It imports neither of those modules."""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field

from . import ERROR, PLAN, TIMEOUT, UNSOLVABLE, SearchResult, TreeNode

MAX_DEPTH = 400  # task network entries processed along one branch


class _Deadline(Exception):
    pass


# formulas: ("and", [f...]) ("or", [f...]) ("not", f) ("atom", pred, (refs)) ("eq", a, b) ("true",) ("false",)
def _formula(node) -> tuple:
    if node.is_and():
        return ("and", [_formula(a) for a in node.args])
    if node.is_or():
        return ("or", [_formula(a) for a in node.args])
    if node.is_not():
        return ("not", _formula(node.arg(0)))
    if node.is_fluent_exp():
        return ("atom", node.fluent().name, tuple(_ref(a) for a in node.args))
    if node.is_equals():
        return ("eq", _ref(node.arg(0)), _ref(node.arg(1)))
    if node.is_bool_constant():
        return ("true",) if node.bool_constant_value() else ("false",)
    raise ValueError(f"unsupported condition {node}")


def _ref(node) -> str:
    if node.is_parameter_exp():
        return "?" + node.parameter().name
    if node.is_object_exp():
        return node.object().name
    raise ValueError(f"unsupported argument {node}")


def _conj(formulas: list[tuple]) -> tuple:
    flat = []
    for f in formulas:
        flat += f[1] if f[0] == "and" else [f]
    return ("and", flat)


@dataclass
class _Action:
    name: str
    params: list[tuple[str, str]]
    pre: tuple
    add: list[tuple[str, tuple[str, ...]]]
    dele: list[tuple[str, tuple[str, ...]]]


@dataclass
class _Method:
    name: str
    task: str
    task_args: tuple[str, ...]
    params: list[tuple[str, str]]
    pre: tuple
    subtasks: list[tuple[str, tuple[str, ...]]]


@dataclass
class Compiled:
    actions: dict[str, _Action] = field(default_factory=dict)
    methods: dict[str, list[_Method]] = field(default_factory=dict)
    supertypes: dict[str, set[str]] = field(default_factory=dict)


def compile_domain(base) -> Compiled:
    c = Compiled()
    for t in base.user_types:
        chain, cur = set(), t
        while cur is not None:
            chain.add(cur.name)
            cur = cur.father
        c.supertypes[t.name] = chain
    for a in base.actions:
        adds, dels = [], []
        for e in a.effects:
            if not e.is_assignment() or not e.condition.is_true():
                raise ValueError(f"action {a.name}: only plain effects are supported")
            atom = (e.fluent.fluent().name, tuple(_ref(x) for x in e.fluent.args))
            (adds if e.value.bool_constant_value() else dels).append(atom)
        c.actions[a.name] = _Action(
            a.name,
            [(p.name, p.type.name) for p in a.parameters],
            _conj([_formula(p) for p in a.preconditions]),
            adds,
            dels,
        )
    for m in base.methods:
        subs = []
        for st in total_order(m, f"method {m.name}"):
            target = st.task
            subs.append((target.name, tuple(_ref(x) for x in st.parameters)))
        c.methods.setdefault(m.achieved_task.task.name, []).append(
            _Method(
                m.name,
                m.achieved_task.task.name,
                tuple("?" + p.name for p in m.achieved_task.parameters),
                [(p.name, p.type.name) for p in m.parameters],
                _conj([_formula(p) for p in m.preconditions]),
                subs,
            )
        )
    return c


def total_order(network, what: str) -> list:
    """The subtasks of a method or task network in their total order (`:ordered-subtasks`, or
    `:subtasks` with `:ordering` constraints that order them all)."""
    subs = list(network.subtasks)
    if len(subs) < 2:
        return subs
    order = network.total_order()
    if order is None:
        raise ValueError(f"{what}: its subtasks are only partially ordered (total order only)")
    by_id = {st.identifier: st for st in subs}
    return [by_id[i] for i in order]


class _Var:
    """An open parameter: bound later, by whatever binds it first."""

    __slots__ = ("type", "id")
    _ids = itertools.count()

    def __init__(self, typ: str):
        self.type, self.id = typ, next(self._ids)

    def __repr__(self) -> str:
        return f"_{self.type}{self.id}"


class _State:
    """The facts that hold: a set to test them, and per predicate a tuple of its facts to join
    with. The tuples' order is fixed (sorted at the start, then kept, additions sorted at the
    end), so which of two like objects the search binds first never depends on string hashing,
    as iterating the set would."""

    __slots__ = ("facts", "by_pred")

    def __init__(self, facts: frozenset, by_pred: dict[str, tuple]):
        self.facts, self.by_pred = facts, by_pred

    @classmethod
    def of(cls, init) -> _State:
        by_pred: dict[str, list] = {}
        for fact in sorted(set(init)):
            by_pred.setdefault(fact[0], []).append(fact)
        return cls(frozenset(init), {k: tuple(v) for k, v in by_pred.items()})

    def __contains__(self, fact: tuple) -> bool:
        return fact in self.facts

    def after(self, dels: set, adds: set) -> _State:
        facts = (self.facts - dels) | adds
        by_pred = dict(self.by_pred)
        for pred in {f[0] for f in dels} | {f[0] for f in adds}:
            kept = tuple(f for f in self.by_pred.get(pred, ()) if f in facts)
            new = sorted(f for f in adds if f[0] == pred and f not in self.facts)
            by_pred[pred] = kept + tuple(new)
        return _State(facts, by_pred)


class Search:
    def __init__(self, comp: Compiled, objects: list[tuple[str, str]], init, goals, deadline: float):
        self.c = comp
        self.types = {n: comp.supertypes.get(t, {t, "thing", "object"}) | {"object"} for n, t in objects}
        self.by_type: dict[str, list[str]] = {}
        for n, _t in objects:
            for t in self.types[n]:
                self.by_type.setdefault(t, []).append(n)
        self.goals = goals
        self.deadline = deadline
        self.expansions = 0
        self.cut = False  # a branch reached MAX_DEPTH: exhausting the rest proves nothing
        self.state0 = _State.of(init)

    # -- bindings ----------------------------------------------------------------------------
    @staticmethod
    def _val(x, b: dict):
        while isinstance(x, _Var) and x in b:
            x = b[x]
        return x

    def _fits(self, obj: str, var: _Var) -> bool:
        return var.type in self.types.get(obj, ())

    def _holds(self, f: tuple, env: dict, b: dict, state: _State) -> bool:
        k = f[0]
        if k == "and":
            return all(self._holds(g, env, b, state) for g in f[1])
        if k == "or":
            return any(self._holds(g, env, b, state) for g in f[1])
        if k == "not":
            return not self._holds(f[1], env, b, state)
        if k == "atom":
            return (f[1], *(self._val(env.get(a, a), b) for a in f[2])) in state
        if k == "eq":
            return self._val(env.get(f[1], f[1]), b) == self._val(env.get(f[2], f[2]), b)
        return k == "true"

    def _bindings(self, f: tuple, env: dict, b: dict, state: _State):
        """Every extension of b under which f holds: positive atoms joined with the state,
        then what is still open and needed enumerated by type."""
        atoms = [g for g in (f[1] if f[0] == "and" else [f]) if g[0] == "atom"]
        rest = [g for g in (f[1] if f[0] == "and" else [f]) if g[0] != "atom"]

        def join(i: int, b: dict):
            if i == len(atoms):
                yield from self._close(rest, env, b, state)
                return
            pred, refs = atoms[i][1], atoms[i][2]
            vals = [self._val(env.get(r, r), b) for r in refs]
            if not any(isinstance(v, _Var) for v in vals):
                if (pred, *vals) in state:
                    yield from join(i + 1, b)
                return
            for fact in state.by_pred.get(pred, ()):
                self._tick()
                if len(fact) != len(vals) + 1:
                    continue
                nb = b
                ok = True
                for v, o in zip(vals, fact[1:]):
                    v = self._val(v, nb)
                    if isinstance(v, _Var):
                        if not self._fits(o, v):
                            ok = False
                            break
                        nb = {**nb, v: o}
                    elif v != o:
                        ok = False
                        break
                if ok:
                    yield from join(i + 1, nb)

        # most bound atoms first
        atoms.sort(key=lambda g: sum(isinstance(self._val(env.get(r, r), b), _Var) for r in g[2]))
        yield from join(0, b)

    def _close(self, rest: list, env: dict, b: dict, state: _State):
        open_vars = []
        for g in rest:
            for v in _refs(g):
                x = self._val(env.get(v, v), b)
                if isinstance(x, _Var) and x not in open_vars:
                    open_vars.append(x)
        for combo in itertools.product(*[self.by_type.get(v.type, []) for v in open_vars]):
            self._tick()
            nb = {**b, **dict(zip(open_vars, combo))}
            if all(self._holds(g, env, nb, state) for g in rest):
                yield nb

    # -- search ------------------------------------------------------------------------------
    def run(self, root: tuple[str, tuple[str, ...]]):
        return self.run_network([root])

    def run_network(self, tasks: list[tuple[str, tuple[str, ...]]]):
        """(plan, tree, bindings) for the ordered initial tasks, or None. Every argument in the
        tree is bound: one still open when the plan is found (nothing constrains it) takes the
        first object of its type."""
        nodes: list[TreeNode] = [TreeNode("root", ())]
        result = self._seek([(name, tuple(args), 0) for name, args in tasks], {}, self.state0, [], nodes, 0)
        if result is None:
            return None
        plan, nodes, b = result
        b = dict(b)
        for n in nodes:
            n.args = tuple(self._ground(a, b) for a in n.args)
        return plan, nodes, b

    def _ground(self, x, b: dict) -> str:
        x = self._val(x, b)
        if isinstance(x, _Var):
            pick = (self.by_type.get(x.type) or [""])[0]
            b[x] = pick
            return pick
        return str(x)

    def _tick(self) -> None:
        self.expansions += 1
        if self.expansions % 200 == 0 and time.perf_counter() > self.deadline:
            raise _Deadline()

    def _seek(self, network, b, state, plan, nodes, depth):
        self._tick()
        if not network:
            if all(g in state for g in self.goals):
                return plan, nodes, b
            return None
        if depth > MAX_DEPTH:
            self.cut = True
            return None
        (name, args, parent), rest = network[0], network[1:]
        if name in self.c.actions:
            act = self.c.actions[name]
            env = {f"?{p}": a for (p, _t), a in zip(act.params, args)}
            for nb in self._bindings(act.pre, env, b, state):
                ground = tuple(self._val(a, nb) for a in args)
                if any(isinstance(g, _Var) for g in ground):
                    # a parameter no precondition binds: any object of its type
                    opens = [g for g in ground if isinstance(g, _Var)]
                    choices = itertools.product(*[self.by_type.get(v.type, []) for v in opens])
                else:
                    choices, opens = [()], []
                for combo in choices:
                    self._tick()
                    fb = {**nb, **dict(zip(opens, combo))}
                    g = tuple(self._val(a, fb) for a in args)
                    genv = {f"?{p}": a for (p, _t), a in zip(act.params, g)}
                    dels = {(p, *(genv.get(x, x) for x in xs)) for p, xs in act.dele}
                    adds = {(p, *(genv.get(x, x) for x in xs)) for p, xs in act.add}
                    new_state = state.after(dels, adds)
                    idx = len(nodes)
                    nodes.append(TreeNode(name, g))
                    nodes[parent].children.append(idx)
                    found = self._seek(rest, fb, new_state, plan + [(name, g)], nodes, depth + 1)
                    if found:
                        return found
                    nodes[parent].children.pop()
                    del nodes[idx:]
            return None
        for m in self.c.methods.get(name, []):
            env = {}
            fresh = {}
            for p, t in m.params:
                env[f"?{p}"] = fresh[p] = _Var(t)
            nb = dict(b)
            ok = True
            for formal, actual in zip(m.task_args, args):
                v = env[formal]
                a = self._val(actual, nb)
                if isinstance(a, _Var):
                    nb[v] = a if v.type in ("thing", "object") or v.type == a.type else a
                elif self._fits(a, v):
                    nb[v] = a
                else:
                    ok = False
                    break
            if not ok:
                continue
            for mb in self._bindings(m.pre, env, nb, state):
                idx = len(nodes)
                nodes.append(TreeNode(name, tuple(self._val(a, mb) for a in args), m.name))  # bound at the end
                nodes[parent].children.append(idx)
                subs = [(t, tuple(env.get(x, x) for x in xs), idx) for t, xs in m.subtasks]
                found = self._seek(subs + rest, mb, state, plan, nodes, depth + 1)
                if found:
                    return found
                nodes[parent].children.pop()
                del nodes[idx:]
        return None


def _refs(f: tuple):
    k = f[0]
    if k in ("and", "or"):
        for g in f[1]:
            yield from _refs(g)
    elif k == "not":
        yield from _refs(f[1])
    elif k == "atom":
        yield from f[2]
    elif k == "eq":
        yield f[1]
        yield f[2]


def search_tasks(comp: Compiled, objects, init, goals, tasks, deadline: float) -> SearchResult:
    """Any total-order problem: the initial tasks in order, goal facts (may be none) checked at
    the end."""
    start = time.perf_counter()
    search = Search(comp, objects, set(init), list(goals), deadline)
    try:
        found = search.run_network(tasks)
    except _Deadline:
        return SearchResult(TIMEOUT, "no plan by the deadline; search stopped", seconds=time.perf_counter() - start)
    except RecursionError as exc:
        return SearchResult(ERROR, f"in-process planner: {exc}", seconds=time.perf_counter() - start)
    seconds = time.perf_counter() - start
    if found is None and search.cut:
        # not a proof: a plan may need a longer branch (Towers of Hanoi with 9 discs takes 511 moves)
        why = f"in-process planner: no decomposition of the tasks within a depth of {MAX_DEPTH} task-network entries"
        return SearchResult(UNSOLVABLE, why, seconds=seconds, bounded=True)
    if found is None:
        return SearchResult(UNSOLVABLE, "in-process planner: no decomposition of the tasks", seconds=seconds)
    plan, nodes, _b = found
    return SearchResult(PLAN, "", [(n, tuple(str(x) for x in a)) for n, a in plan], nodes, seconds)

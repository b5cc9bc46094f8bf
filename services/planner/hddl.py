"""Any HDDL domain and problem (total order, IPC 2020 HDDL), not only the learned ALFRED ones:
read, planned by any backend under a hard deadline, and the plan written in the IPC 2020 HTN
plan format (primitive actions, `root`, and every decomposition `task args -> method subtasks`)
that PANDA's verifier reads.

- `inprocess` reads the files with unified-planning and searches in a child process of a
  fork server, killed at the deadline (pure Python cannot be interrupted from outside);
- `aries`: unified-planning reads them in a killable child, and Aries searches in its own
  killable server;
- `panda` reads the text itself (so it takes HDDL that unified-planning refuses);
- `portfolio` races `inprocess` and `panda` (backends/portfolio.py) and returns a plan only
  once PANDA's verifier accepts it.

What a backend cannot take (a partial-order network, a `forall` goal, a name that is both a
type and an object) is UNSUPPORTED with the construct named, never a crash."""

from __future__ import annotations

import os
import re
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from ..common.config import HDDL_MAX_TEXT_BYTES
from ..common.contracts import ERROR, TIMEOUT, UNSUPPORTED, TreeNode
from .backends import SearchResult, workers
from .backends.inprocess import total_order
from .backends.panda import verdict

BACKENDS = ("inprocess", "aries", "panda", "portfolio")
MAX_TEXT_BYTES = HDDL_MAX_TEXT_BYTES  # a domain or a problem (config.py)


class Unsupported(ValueError):
    """The input uses a construct the backend does not support; the message names it."""


def domain_name(text: str) -> str:
    m = re.search(r"\(\s*define\s*\(\s*domain\s+([^\s()]+)", text, re.I)
    return m.group(1).lower() if m else ""


def check_text(domain_text: str, problem_text: str) -> None:
    """Refuse what no backend should parse: empty or oversized input."""
    for what, text in (("domain", domain_text), ("problem", problem_text)):
        if not text.strip():
            raise ValueError(f"the {what} is empty")
        if len(text.encode()) > MAX_TEXT_BYTES:
            raise ValueError(f"the {what} has {len(text.encode())} bytes; the limit is {MAX_TEXT_BYTES}")


def read_up(domain_text: str, problem_text: str):
    """The unified-planning HierarchicalProblem of the two texts."""
    from unified_planning.io import PDDLReader

    from .domains import _quiet_up

    _quiet_up()
    import unified_planning.shortcuts as ups

    ups.get_environment().error_used_name = False  # HDDL allows a type and an object of one name
    # from the texts, not from files: a child killed at its deadline mid-read left its temporary
    # directory behind. A byte-order mark goes as the reader's own file reading drops it.
    try:
        bom = "\ufeff"
        return PDDLReader().parse_problem_string(domain_text.removeprefix(bom), problem_text.removeprefix(bom))
    except Exception as exc:  # the reader's own words name the construct
        raise Unsupported(f"unified-planning's HDDL reader refuses it: {type(exc).__name__}: {exc}") from None


@dataclass
class GroundProblem:
    """What the in-process search takes: objects, initial facts, goal facts, the initial tasks."""

    objects: list[tuple[str, str]]
    init: set[tuple[str, ...]]
    goals: list[tuple[str, ...]]
    tasks: list[tuple[str, tuple[str, ...]]]


def ground_problem(up) -> GroundProblem:
    objects = [(o.name, o.type.name) for o in up.all_objects]
    init = set()
    for fluent, value in up.explicit_initial_values.items():
        if not fluent.is_fluent_exp() or not value.is_bool_constant():
            raise Unsupported(f"an initial value that is not a boolean fact: {fluent} = {value}")
        if value.bool_constant_value():
            init.add((fluent.fluent().name, *(str(a) for a in fluent.args)))
    goals = []
    for g in up.goals:
        for atom in g.args if g.is_and() else [g]:
            if not atom.is_fluent_exp() or not all(a.is_object_exp() for a in atom.args):
                kind = "forall" if atom.is_forall() else "exists" if atom.is_exists() else str(atom)
                raise Unsupported(f"a goal that is not a conjunction of ground facts: {kind}")
            goals.append((atom.fluent().name, *(str(a) for a in atom.args)))
    if up.task_network.variables:
        raise Unsupported("an initial task network with parameters")
    try:
        ordered = total_order(up.task_network, "the initial task network")
    except ValueError as exc:
        raise Unsupported(str(exc)) from None
    tasks = [(st.task.name, tuple(str(a) for a in st.parameters)) for st in ordered]
    return GroundProblem(objects, init, goals, tasks)


def _inprocess(domain_text: str, problem_text: str, timeout_s: float, send) -> None:
    """The child's work: read, compile and search, then send (outcome, reason, actions, tree, bounded)."""
    from .backends.inprocess import compile_domain, search_tasks

    start = time.perf_counter()
    try:
        up = read_up(domain_text, problem_text)
        try:
            comp = compile_domain(up)
        except ValueError as exc:
            raise Unsupported(str(exc)) from None
        gp = ground_problem(up)
        res = search_tasks(comp, gp.objects, gp.init, gp.goals, gp.tasks, start + timeout_s)
        tree = [(n.task, n.args, n.method, n.children) for n in res.tree]
        send((res.outcome, res.reason, res.actions, tree, res.bounded))
    except Unsupported as exc:
        send((UNSUPPORTED, str(exc), [], [], False))
    except Exception as exc:  # a bug or a malformed input: an answer, not a dead child
        send((ERROR, f"in-process planner: {type(exc).__name__}: {exc}", [], [], False))


def _child(domain_text: str, problem_text: str, timeout_s: float, conn) -> None:
    os.setpgid(0, 0)
    _inprocess(domain_text, problem_text, timeout_s, conn.send)
    conn.close()


def _not_started(timeout_s: float, start: float) -> SearchResult:
    why = f"no plan within {timeout_s:.3g} s: the search's process was still starting (the fork server's first start)"
    return SearchResult(TIMEOUT, why, seconds=time.perf_counter() - start)


def _end(proc, parent) -> None:
    """The child killed with its group if it still runs and reaped, the pipe closed."""
    workers.kill(proc)
    parent.close()


def solve_inprocess(domain_text: str, problem_text: str, timeout_s: float, cancelled=None) -> SearchResult:
    start = time.perf_counter()
    ctx = workers.context()
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(domain_text, problem_text, timeout_s, child), daemon=True)
    if not workers.start_by(proc, child, start + timeout_s + workers.GRACE_S):
        parent.close()
        return _not_started(timeout_s, start)
    deadline = start + timeout_s
    try:
        while True:
            if parent.poll(0.005):
                try:
                    outcome, reason, actions, tree, bounded = parent.recv()
                except EOFError:
                    return SearchResult(ERROR, "the in-process search died", seconds=time.perf_counter() - start)
                nodes = [TreeNode(t, tuple(a), m, list(c)) for t, a, m, c in tree]
                steps = [(n, tuple(a)) for n, a in actions]
                return SearchResult(outcome, reason, steps, nodes, time.perf_counter() - start, bounded)
            if cancelled is not None and cancelled():
                return SearchResult(ERROR, "cancelled by the caller", seconds=time.perf_counter() - start)
            if time.perf_counter() > deadline + workers.GRACE_S or not proc.is_alive() and not parent.poll(0):
                why = f"no plan within {timeout_s:.3g} s; search killed" if proc.is_alive() else "the search died"
                return SearchResult(TIMEOUT if proc.is_alive() else ERROR, why, seconds=time.perf_counter() - start)
    finally:
        _end(proc, parent)


def _up_child(domain_text: str, problem_text: str, conn) -> None:
    """The child's part for a backend that speaks unified-planning's protocol (aries): read the
    texts, send the problem as a Problem message, then turn the backend's answer (a
    PlanGenerationResult message) into the plan. Every message is a tuple, its kind first."""
    os.setpgid(0, 0)
    try:
        try:
            up = read_up(domain_text, problem_text)
        except Unsupported as exc:
            conn.send(("ended", UNSUPPORTED, str(exc)))
            return
        from unified_planning.grpc.proto_writer import ProtobufWriter

        try:
            problem = ProtobufWriter().convert(up).SerializeToString()
        except Exception as exc:  # a construct the protocol cannot carry
            conn.send(("ended", ERROR, f"cannot send the problem to the planner: {exc}"))
            return
        conn.send(("problem", problem))
        from unified_planning.grpc.generated import unified_planning_pb2 as proto

        from .backends.aries import plan_of

        res = plan_of(proto.PlanGenerationResult.FromString(conn.recv_bytes()), up, 0.0)
        conn.send(
            ("plan", res.outcome, res.reason, res.actions, [(n.task, n.args, n.method, n.children) for n in res.tree])
        )
    except (EOFError, BrokenPipeError):  # the parent gave up (a deadline, a cancel)
        pass
    except Exception as exc:  # a malformed input: an answer, not a dead child
        conn.send(("ended", ERROR, f"reading the HDDL: {type(exc).__name__}: {exc}"))
    finally:
        conn.close()


def _reply(conn, proc, until: float, cancelled, start: float, late: str):
    """The child's next message, or the SearchResult that ends the request: past `until` (late:
    the reason), on the caller's cancel, or when the child died."""
    while True:
        if conn.poll(0.005):
            try:
                return conn.recv()
            except EOFError:
                return SearchResult(ERROR, "the HDDL reader died", seconds=time.perf_counter() - start)
        if cancelled is not None and cancelled():
            return SearchResult(ERROR, "cancelled by the caller", seconds=time.perf_counter() - start)
        if time.perf_counter() > until:
            return SearchResult(TIMEOUT, late, seconds=time.perf_counter() - start)
        if not proc.is_alive() and not conn.poll(0):
            return SearchResult(ERROR, "the HDDL reader died", seconds=time.perf_counter() - start)


def solve_up_text(backend, domain_text: str, problem_text: str, timeout_s: float, cancelled=None) -> SearchResult:
    """A backend that takes unified-planning's protocol (aries: `search(problem message, ...)`)
    on a user's HDDL. The text is read, and the backend's answer turned into a plan, in a child
    of the fork server killed at the deadline or as soon as the caller cancels; this process
    only relays protocol messages. unified-planning once read the text in the gRPC thread,
    unkillable (3,000 objects, timeout_s 0.5, a caller gone: 4.8 s, holding a search slot)."""
    from unified_planning.grpc.generated import unified_planning_pb2 as proto

    start = time.perf_counter()
    deadline = start + timeout_s
    ctx = workers.context()
    parent, child = ctx.Pipe(duplex=True)
    proc = ctx.Process(target=_up_child, args=(domain_text, problem_text, child), daemon=True)
    if not workers.start_by(proc, child, deadline):
        parent.close()
        return _not_started(timeout_s, start)
    whole = f"reading the problem took the whole {timeout_s:.3g} s; reader killed"
    try:
        msg = _reply(parent, proc, deadline, cancelled, start, whole)
        if isinstance(msg, SearchResult):
            return msg
        if msg[0] == "ended":
            return SearchResult(msg[1], msg[2], seconds=time.perf_counter() - start)
        if time.perf_counter() >= deadline:
            return SearchResult(TIMEOUT, whole, seconds=time.perf_counter() - start)
        answer = backend.search(proto.Problem.FromString(msg[1]), timeout_s, cancelled, start)
        if isinstance(answer, SearchResult):
            return answer
        parent.send_bytes(answer.SerializeToString())
        late = f"reading the planner's answer ran past the {timeout_s:.3g} s deadline; reader killed"
        msg = _reply(parent, proc, deadline + workers.GRACE_S, cancelled, start, late)
        if isinstance(msg, SearchResult):
            return msg
        if msg[0] == "ended":
            return SearchResult(msg[1], msg[2], seconds=time.perf_counter() - start)
        _, outcome, reason, actions, tree = msg
        nodes = [TreeNode(t, tuple(a), m, list(c)) for t, a, m, c in tree]
        return SearchResult(outcome, reason, [(n, tuple(a)) for n, a in actions], nodes, time.perf_counter() - start)
    finally:
        _end(proc, parent)


def solve(backend, domain_text: str, problem_text: str, timeout_s: float, cancelled=None) -> SearchResult:
    """One search of any HDDL problem by backend (an object with `name`), within timeout_s."""
    start = time.perf_counter()
    try:
        check_text(domain_text, problem_text)
        if backend.name == "panda":
            return backend.solve_text(domain_text, problem_text, timeout_s, cancelled)
        if backend.name == "inprocess":
            return solve_inprocess(domain_text, problem_text, timeout_s, cancelled)
        if backend.name == "portfolio":
            until = start + timeout_s
            return backend.race(
                lambda member, stop: solve(member, domain_text, problem_text, until - time.perf_counter(), stop),
                timeout_s,
                accept=lambda res, stop: verified(backend.verifier, domain_text, problem_text, res, until, stop),
                cancelled=cancelled,
            )
        return solve_up_text(backend, domain_text, problem_text, timeout_s, cancelled)
    except Unsupported as exc:
        return SearchResult(UNSUPPORTED, str(exc), seconds=time.perf_counter() - start)


# the IPC 2020 HTN plan format --------------------------------------------------------------


def plan_names(actions: list[tuple[str, tuple[str, ...]]], tree: list[TreeNode]) -> set[str]:
    """Every name a plan and its decomposition tree write (lowercased)."""
    names = {w.lower() for a, args in actions for w in (a, *args)}
    names.update(w.lower() for n in tree for w in (n.task, n.method, *n.args) if w)
    return names


def original_case(*texts: str, names: set[str] | None = None):
    """unified-planning lowercases names, PANDA's verifier does not: each name back as written.
    names (lowercased): only these are looked for, so the table is the plan's size, not the
    text's (every word of a 4.2 MB text once cost 97 MB); words are read one at a time."""
    spelled: dict[str, str] = {}
    for text in texts:
        for m in re.finditer(r"[A-Za-z][\w\-]*", text):
            word = m.group(0)
            low = word.lower()
            if names is None or low in names:
                spelled.setdefault(low, word)
    return lambda name: spelled.get(name.lower(), name)


def ipc_plan(actions: list[tuple[str, tuple[str, ...]]], tree: list[TreeNode], spell=lambda name: name) -> str:
    """The plan as PANDA's verifier reads it: primitives numbered in plan order, then the
    compound tasks; `root` names the top tasks. tree[0] is the root; leaves are primitives, and
    a depth-first walk meets them in plan order (total order). spell: each name as written."""
    leaves: list[int] = []
    # depth first, in order, with a stack of its own (a deep plan overflowed Python's recursion);
    # each node at most once (a cycle or a shared node is no tree)
    stack, seen = list(reversed(tree[0].children)), {0}
    while stack:
        c = stack.pop()
        if c in seen:
            raise ValueError(f"node {c} appears twice in the decomposition tree (a cycle or a shared node)")
        seen.add(c)
        if tree[c].method or tree[c].children:
            stack.extend(reversed(tree[c].children))
        else:
            leaves.append(c)
    if [(tree[i].task, tuple(tree[i].args)) for i in leaves] != [(a, tuple(x)) for a, x in actions]:
        raise ValueError("the decomposition tree's primitives are not the plan's actions")
    ids = {node: k for k, node in enumerate(leaves)}
    for i in range(1, len(tree)):
        if i not in ids:
            ids[i] = len(ids)
    lines = ["==>"]
    lines += [" ".join([str(k), *map(spell, (a, *x))]) for k, (a, x) in enumerate(actions)]
    lines.append(" ".join(["root", *(str(ids[c]) for c in tree[0].children)]))
    for i in sorted((i for i in range(1, len(tree)) if i not in leaves), key=lambda i: ids[i]):
        n = tree[i]
        head = map(spell, (n.task, *n.args, "->", n.method))
        lines.append(" ".join([str(ids[i]), *head, *(str(ids[c]) for c in n.children)]))
    lines.append("<==")
    return "\n".join(lines) + "\n"


def verified(verifier, domain_text: str, problem_text: str, res: SearchResult, until: float, stop) -> tuple[bool, str]:
    """PANDA's verifier (a PandaBackend's, confined as its searches are) on a search's plan for
    the texts, given until `until` (time.perf_counter) and at least a second, stopped when
    stop() turns true: (valid, what it said)."""
    try:
        plan = written_plan(res, domain_text, problem_text)
    except ValueError as exc:
        return False, f"the plan cannot be written for the verifier: {exc}"
    left = max(until - time.perf_counter(), 1.0)
    valid, said = verifier.verify_text(domain_text, problem_text, plan, left, stop)
    if valid:
        res.plan_text = plan  # the answer's text: written once
    return valid, said


def written_plan(res: SearchResult, domain_text: str, problem_text: str) -> str:
    """A search's plan in the IPC format, each name spelled as the texts write it; ValueError
    when its tree is no decomposition of its actions."""
    try:
        spell = original_case(domain_text, problem_text, names=plan_names(res.actions, res.tree))
        return ipc_plan(res.actions, res.tree, spell)
    except IndexError as exc:  # a child index outside the tree
        raise ValueError(f"the decomposition tree is malformed: {exc}") from exc


def verify(parser_bin: str, domain: Path, problem: Path, plan: Path, timeout_s: float = 120.0) -> tuple[bool, str]:
    """PANDA's verifier (`pandaPIparser -v`) on a plan: (valid, what it said)."""
    try:
        run = subprocess.run(
            [parser_bin, "-v", str(domain), str(problem), str(plan)],
            capture_output=True,
            text=True,
            timeout=timeout_s,
            start_new_session=True,
        )
    except subprocess.TimeoutExpired:
        return False, f"the verifier did not answer within {timeout_s:.0f} s"
    return verdict(run.stdout + run.stderr)

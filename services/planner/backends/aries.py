"""Aries, the default backend: the `up-aries` wheel's binary, driven over unified-planning's
gRPC protocol. Each search slot keeps one Aries server process in its own process group; a
search that outlives its deadline (or is cancelled) has its process group killed and the slot
gets a fresh server. Problems are built as unified-planning objects from the domain parsed
once, never re-parsed from text."""

from __future__ import annotations

import os
import queue
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import grpc

from . import ERROR, PLAN, TIMEOUT, UNSOLVABLE, SearchResult, TreeNode, dies_with_parent

_STATUS = {
    "SOLVED_SATISFICING": PLAN,
    "SOLVED_OPTIMALLY": PLAN,
    "UNSOLVABLE_PROVEN": UNSOLVABLE,
    "UNSOLVABLE_INCOMPLETELY": UNSOLVABLE,
    "TIMEOUT": TIMEOUT,
    "MEMOUT": ERROR,
    "INTERNAL_ERROR": ERROR,
    "UNSUPPORTED_PROBLEM": ERROR,
}


def aries_executable() -> Path:
    """The binary in the up-aries wheel, found without importing the package (which imports
    unified-planning's engines: 1.5 s, for a process that may never ask Aries)."""
    import importlib.util

    spec = importlib.util.find_spec("up_aries")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError("the up-aries package is not installed")
    exe = Path(list(spec.submodule_search_locations)[0]) / "bin" / "up-aries_linux_amd64"
    if not exe.is_file():
        raise FileNotFoundError(f"the Aries binary is missing from the up-aries wheel ({exe})")
    return exe


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class AriesServer:
    """One Aries process serving unified-planning's gRPC API on a loopback port."""

    def __init__(self, executable: Path):
        self.port = _free_port()
        self.proc = subprocess.Popen(
            dies_with_parent([str(executable), "serve", "--address", f"127.0.0.1:{self.port}"]),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )  # its own process group: killable as one
        self.channel = grpc.insecure_channel(f"127.0.0.1:{self.port}")
        try:
            grpc.channel_ready_future(self.channel).result(timeout=10)
        except grpc.FutureTimeoutError:
            self.kill()
            raise RuntimeError("the Aries server did not start within 10 s") from None
        from unified_planning.grpc.generated import unified_planning_pb2_grpc

        self.stub = unified_planning_pb2_grpc.UnifiedPlanningStub(self.channel)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait()
        self.channel.close()


class AriesBackend:
    name = "aries"

    def __init__(self, slots: int = 2):
        self.executable = aries_executable()
        self._codecs: tuple | None = None  # unified-planning's protocol writer and reader, on first use
        self._idle: queue.LifoQueue[AriesServer] = queue.LifoQueue()
        self._lock = threading.Lock()
        self._all: set[AriesServer] = set()
        self._closed = False
        self.slots = slots

    def _protocol(self):
        """(writer, reader) of unified-planning's protocol, made on the first search: importing
        its engines takes 1.5 s, which a command planning with another backend never needs."""
        with self._lock:
            if self._codecs is None:
                import unified_planning.engines  # noqa: F401  (proto_reader needs it imported first)
                from unified_planning.grpc.proto_reader import ProtobufReader
                from unified_planning.grpc.proto_writer import ProtobufWriter

                self._codecs = (ProtobufWriter(), ProtobufReader())
            return self._codecs

    def _take(self) -> AriesServer:
        try:
            server = self._idle.get_nowait()
            if server.alive():
                return server
            self._forget(server)
        except queue.Empty:
            pass
        server = AriesServer(self.executable)
        with self._lock:
            self._all.add(server)
        return server

    def _forget(self, server: AriesServer) -> None:
        with self._lock:
            self._all.discard(server)
        server.kill()

    def _replace(self) -> None:
        """A fresh server in the background for the one a killed search took: the next search
        finds it ready instead of paying Aries's start-up against its own deadline."""

        def start() -> None:
            try:
                server = AriesServer(self.executable)
            except Exception:  # the next search starts its own and reports why
                return
            with self._lock:
                if self._closed:
                    server.kill()
                    return
                self._all.add(server)
            self._idle.put(server)

        threading.Thread(target=start, name="aries-spare", daemon=True).start()

    def warm(self, n: int) -> None:
        """Start n servers ahead of the first request."""
        for _ in range(n):
            self._idle.put(self._take())

    def solve(self, domain, problem, timeout_s: float, cancelled=None) -> SearchResult:
        """A problem of a learned ALFRED domain (a LoadedDomain and a ProblemIR)."""
        start = time.perf_counter()
        try:
            up_problem = domain.to_up(problem)
        except Exception as exc:  # a domain and problem that do not fit together
            return SearchResult(ERROR, f"cannot build the problem: {exc}", seconds=time.perf_counter() - start)
        return self.solve_up(up_problem, timeout_s, cancelled, start)

    def solve_up(self, up_problem, timeout_s: float, cancelled=None, start: float | None = None) -> SearchResult:
        """Any unified-planning hierarchical problem; the deadline is start + timeout_s (start:
        when the caller's clock started, default now)."""
        start = time.perf_counter() if start is None else start
        try:
            writer, reader = self._protocol()
            problem = writer.convert(up_problem)
        except Exception as exc:  # a construct the protocol cannot carry
            return SearchResult(ERROR, f"cannot send the problem to Aries: {exc}", seconds=time.perf_counter() - start)
        answer = self.search(problem, timeout_s, cancelled, start)
        if isinstance(answer, SearchResult):
            return answer
        return plan_of(answer, up_problem, time.perf_counter() - start, reader)

    def search(self, problem, timeout_s: float, cancelled=None, start: float | None = None):
        """Aries's answer (a PlanGenerationResult message) to a problem in unified-planning's
        protocol (a Problem message), or the SearchResult that ends the search (a timeout, a
        cancel, a failed server). Needs no unified-planning problem object: the HDDL of a user
        is read, and Aries's answer turned into a plan, in a killable child (hddl.solve)."""
        from unified_planning.grpc.generated import unified_planning_pb2 as proto

        start = time.perf_counter() if start is None else start
        timeout_s = max(timeout_s, 0.001)
        request = proto.PlanRequest(problem=problem, engine_options={"optimal": "false"})
        server = self._take()
        call = server.stub.planOneShot.future(request, timeout=max(timeout_s - (time.perf_counter() - start), 0.001))
        deadline = start + timeout_s
        while not call.done():
            if cancelled is not None and cancelled():
                call.cancel()
                self._forget(server)
                self._replace()
                return SearchResult(ERROR, "cancelled by the caller", seconds=time.perf_counter() - start)
            if time.perf_counter() >= deadline:
                call.cancel()
                self._forget(server)  # kill the search itself, not just stop waiting for it
                self._replace()
                return SearchResult(
                    TIMEOUT, f"no plan within {timeout_s:.3g} s; search killed", seconds=time.perf_counter() - start
                )
            time.sleep(0.002)
        try:
            response = call.result()
        except grpc.RpcError as exc:
            self._forget(server)
            if exc.code() == grpc.StatusCode.DEADLINE_EXCEEDED:
                return SearchResult(
                    TIMEOUT, f"no plan within {timeout_s:.3g} s; search killed", seconds=time.perf_counter() - start
                )
            return SearchResult(
                ERROR, f"Aries failed: {exc.code().name} {exc.details()}", seconds=time.perf_counter() - start
            )
        self._idle.put(server)
        return response

    def close(self) -> None:
        with self._lock:
            self._closed = True
            servers = list(self._all)
            self._all.clear()
        for s in servers:
            s.kill()


def plan_of(response, up_problem, seconds: float, reader=None) -> SearchResult:
    """Aries's answer to up_problem as a SearchResult: its actions and decomposition tree."""
    if reader is None:
        import unified_planning.engines  # noqa: F401  (proto_reader needs it imported first)
        from unified_planning.grpc.proto_reader import ProtobufReader

        reader = ProtobufReader()
    try:
        result = reader.convert(response, up_problem)
    except Exception as exc:
        return SearchResult(ERROR, f"cannot read Aries's answer: {exc}", seconds=seconds)
    outcome = _STATUS.get(result.status.name, ERROR)
    if outcome != PLAN:
        logs = " ".join(m.message for m in getattr(result, "log_messages", None) or [])[:300]
        return SearchResult(
            outcome, f"Aries: {result.status.name.lower()}{'; ' + logs if logs else ''}", seconds=seconds
        )
    actions = [(a.action.name, tuple(str(x) for x in a.actual_parameters)) for a in result.plan.action_plan.actions]
    return SearchResult(PLAN, "", actions, decomposition_tree(up_problem, result.plan), seconds)


def decomposition_tree(problem, plan) -> list[TreeNode]:
    """The plan's decomposition as a flat tree, children in their method's order."""
    nodes = [TreeNode("root", ())]

    def ordered(items: dict, network) -> list:
        # The network's total order, not its declaration order: `:ordering` may reorder them
        # (the IPC Transport problems do).
        order = network.total_order() if len(network.subtasks) > 1 else None
        order = order or [st.identifier for st in network.subtasks]
        rank = {ident: i for i, ident in enumerate(order)}
        return [items[k] for k in sorted(items, key=lambda k: (rank.get(k, len(rank)), k))]

    def add(instance, parent: int) -> None:
        idx = len(nodes)
        if hasattr(instance, "method"):
            m = instance.method
            value = {p.name: str(v) for p, v in zip(m.parameters, instance.parameters)}
            task_args = tuple(value.get(str(getattr(a, "name", a)), str(a)) for a in m.achieved_task.parameters)
            nodes.append(TreeNode(m.achieved_task.task.name, task_args, m.name))
            nodes[parent].children.append(idx)
            for child in ordered(instance.decomposition.subtasks, m):
                add(child, idx)
        else:
            nodes.append(TreeNode(instance.action.name, tuple(str(a) for a in instance.actual_parameters)))
            nodes[parent].children.append(idx)

    for inst in ordered(plan.decomposition.subtasks, problem.task_network):
        add(inst, 0)
    return nodes

"""The portfolio backend: the in-process search and PANDA on the same problem at once, within
one deadline. The first definitive answer is kept (a plan, or a proof that there is none: an
UNSOLVABLE no bound of the member's search cut short) and the other search is killed, through
the same `cancelled` hook a caller's cancel uses. It holds two of the planner's search slots
(`search_slots`): two searches run, and the slots say so.

A plan for a user's HDDL is returned only once PANDA's verifier accepts it (hddl.solve passes
`accept`); a member's plan the verifier rejects counts as that member's failure, and the race
goes on with the other."""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable

from prometheus_client import Counter

from ...common.contracts import UNSUPPORTED
from . import ERROR, PLAN, TIMEOUT, UNSOLVABLE, Backend, SearchResult

# past the deadline, how long a member may take to answer (its own grace, a verifier's run)
# before the race gives up on it; a member polls `cancelled` every few milliseconds
LATE_S = 5.0
log = logging.getLogger(__name__)
WINS = Counter(
    "htnlift_planner_portfolio_answers_total",
    "which member of the portfolio gave its definitive answer, by outcome",
    ["member", "outcome"],
)

# run(member, stop) -> SearchResult; accept(result, stop) -> (accepted, what the verifier said)
Run = Callable[[Backend, Callable[[], bool]], SearchResult]
Accept = Callable[[SearchResult, Callable[[], bool]], tuple[bool, str]]


class PortfolioBackend:
    name = "portfolio"
    search_slots = 2  # of the engine's planner.max_concurrent: two searches run

    def __init__(self, members: list[Backend], verifier):
        if len(members) < 2:
            raise ValueError("a portfolio needs at least two backends")
        self.members = list(members)
        self.verifier = verifier  # a PandaBackend: verify_text checks the plans of a user's HDDL (hddl.solve)

    def solve(self, domain, problem, timeout_s: float, cancelled=None) -> SearchResult:
        """A problem of a learned ALFRED domain, as every member reads it."""
        return self.race(lambda m, stop: m.solve(domain, problem, timeout_s, stop), timeout_s, cancelled=cancelled)

    def race(self, run: Run, timeout_s: float, accept: Accept | None = None, cancelled=None) -> SearchResult:
        """Every member's run at once; the first accepted plan or unbounded UNSOLVABLE, else the
        members' outcomes combined. Returns once every member has ended (the losers' searches and
        any verifier are stopped through `stop`, within milliseconds), or LATE_S after that."""
        start = time.perf_counter()
        decided = threading.Event()
        answers: queue.Queue[tuple[str, SearchResult]] = queue.Queue(maxsize=len(self.members))

        def stop() -> bool:
            return decided.is_set() or (cancelled is not None and cancelled())

        def one(member: Backend) -> None:
            try:
                res = run(member, stop)
                if res.outcome == PLAN and accept is not None and not decided.is_set():
                    ok, said = accept(res, stop)
                    if not ok:
                        why = said.strip().splitlines()[-1] if said.strip() else "no verdict"
                        res = SearchResult(
                            ERROR, f"its plan was rejected by PANDA's verifier: {why}", seconds=res.seconds
                        )
            except Exception as exc:  # a member's bug is its failure, not the portfolio's
                res = SearchResult(ERROR, f"{type(exc).__name__}: {exc}")
            answers.put((member.name, res))

        threads = [
            threading.Thread(target=one, args=(m,), name=f"portfolio-{m.name}", daemon=True) for m in self.members
        ]
        for t in threads:
            t.start()
        ended: dict[str, SearchResult] = {}
        winner = None
        try:
            while len(ended) < len(self.members):
                left = start + timeout_s + LATE_S - time.perf_counter()
                try:
                    name, res = answers.get(timeout=max(left, 0.001))
                except queue.Empty:
                    break
                ended[name] = res
                if res.outcome == PLAN or res.outcome == UNSOLVABLE and not res.bounded:
                    winner = name
                    break
        finally:
            decided.set()
            for t in threads:  # the losers see `stop` within milliseconds and kill their searches
                t.join(timeout=LATE_S)
            for t in threads:
                if t.is_alive():  # a member that ignores `stop`: its slot is given back all the same
                    log.error("a portfolio member outlived its race", extra={"member": t.name})
        seconds = time.perf_counter() - start
        if winner is not None:
            res = ended[winner]
            WINS.labels(winner, res.outcome).inc()
            res.reason = f"{winner}: {res.reason}" if res.reason else f"found by {winner}"
            res.seconds = seconds
            return res
        return _combined(self.members, ended, timeout_s, seconds, cancelled)

    def close(self) -> None:
        """The members are the engine's own backends, closed by it."""


def _combined(members, ended: dict[str, SearchResult], timeout_s: float, seconds: float, cancelled) -> SearchResult:
    """No member answered definitively: TIMEOUT when any ran out of time (or never answered),
    else UNSOLVABLE (bounded) when one found none within its search's bound, UNSUPPORTED when
    every one lacks a construct, ERROR otherwise; the reason names each."""
    if cancelled is not None and cancelled():
        return SearchResult(ERROR, "cancelled by the caller", seconds=seconds)
    parts = []
    outcomes = set()
    for m in members:
        res = ended.get(m.name)
        if res is None:
            outcomes.add(TIMEOUT)
            parts.append(f"{m.name}: no answer within {timeout_s:.3g} s")
        else:
            outcomes.add(res.outcome)
            parts.append(f"{m.name}: {res.reason or res.outcome}")
    if TIMEOUT in outcomes:
        outcome = TIMEOUT
    elif UNSOLVABLE in outcomes:  # only a bounded one reaches here: an unbounded one wins the race
        return SearchResult(UNSOLVABLE, "; ".join(parts), seconds=seconds, bounded=True)
    elif outcomes == {UNSUPPORTED}:
        outcome = UNSUPPORTED
    else:
        outcome = ERROR
    return SearchResult(outcome, "; ".join(parts), seconds=seconds)

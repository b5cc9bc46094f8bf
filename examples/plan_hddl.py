"""Plan a user's own HDDL domain and problem with the running planner service (PlanHDDL).

    python examples/plan_hddl.py DOMAIN.hddl PROBLEM.hddl [--planner 127.0.0.1:50053] [--backend panda] [--timeout 10]

Prints the outcome, the search time and the plan in the IPC 2020 HTN plan format; exits 0 on a plan.
Start a stack first (`make up`) or point --planner at one."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import grpc

from htnlift.common.pb import planner_pb2, planner_pb2_grpc


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("domain", type=Path)
    p.add_argument("problem", type=Path)
    p.add_argument("--planner", default="127.0.0.1:50053", help="the planner service's gRPC address")
    p.add_argument("--backend", default="", help="inprocess, aries or panda (default: the service's)")
    p.add_argument("--timeout", type=float, default=10.0, help="the search's hard deadline, seconds")
    args = p.parse_args()

    request = planner_pb2.PlanHDDLRequest(
        domain=args.domain.read_text(), problem=args.problem.read_text(), backend=args.backend, timeout_s=args.timeout
    )
    with grpc.insecure_channel(args.planner) as channel:
        # the deadline of the call: the search's own, and a little for reading the files
        reply = planner_pb2_grpc.PlannerStub(channel).PlanHDDL(request, timeout=args.timeout + 30)
    outcome = planner_pb2.PlanOutcome.Name(reply.outcome)
    print(
        f"{outcome} by {reply.backend} in {reply.search_seconds:.3f} s: {reply.actions} actions {reply.reason}".strip()
    )
    if reply.outcome == planner_pb2.PLAN:
        print(reply.plan, end="")
    return 0 if reply.outcome == planner_pb2.PLAN else 1


if __name__ == "__main__":
    sys.exit(main())

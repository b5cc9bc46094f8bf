"""Parse an instruction into a formal goal with the running llm service (ParseInstruction).

    python examples/parse_instruction.py "Put a washed apple in the fridge." [--llm 127.0.0.1:50051] [--parser learned]

Prints the formal goal: task type, object, parent, movable receptacle, toggle, sliced, confidence."""

from __future__ import annotations

import argparse
import sys

import grpc

from htnlift.common.pb import llm_pb2, llm_pb2_grpc


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("goal", help="the goal sentence")
    p.add_argument("--step", action="append", default=[], help="a step-by-step instruction (repeatable)")
    p.add_argument("--llm", default="127.0.0.1:50051", help="the llm service's gRPC address")
    p.add_argument("--parser", default="", help="learned, llm or dissertation (default: the service's)")
    args = p.parse_args()

    request = llm_pb2.ParseInstructionRequest(goal=args.goal, steps=args.step, parser=args.parser)
    with grpc.insecure_channel(args.llm) as channel:
        try:
            reply = llm_pb2_grpc.LlmStub(channel).ParseInstruction(request, timeout=120)
        except grpc.RpcError as exc:
            print(f"llm: {exc.code().name} {exc.details()}", file=sys.stderr)
            return 2
    g = reply.goal
    print(f"parser: {reply.parser}")
    for name in ("task_type", "object", "parent", "mrecep", "toggle", "sliced", "confidence"):
        print(f"{name:10} {getattr(g, name)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

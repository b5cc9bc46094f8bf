"""Run one episode on a remote stack: the controller service parses the instruction, explores
and maps, plans and acts in a scene, and answers with the outcome.

    python examples/run_episode.py SCENE_DIR ["an instruction"] [--controller 127.0.0.1:50054] [--perception noisy]

SCENE_DIR is an ALFRED trajectory directory (its traj_data.json) inside the controller's
request roots; without an instruction, the trajectory's own goal sentence is used. Exits 0 on
task success."""

from __future__ import annotations

import argparse
import sys

import grpc

from htnlift.common.pb import controller_pb2, controller_pb2_grpc


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scene", help="a trajectory directory whose scene the simulator loads")
    p.add_argument("instruction", nargs="?", default="", help="the goal sentence (default: the annotation's)")
    p.add_argument("--controller", default="127.0.0.1:50054", help="the controller service's gRPC address")
    p.add_argument("--annotation", type=int, default=0, help="which of the trajectory's annotations")
    p.add_argument("--data", default="", help="the split the scene belongs to (default: found from the scene's path)")
    p.add_argument("--perception", default="gt", choices=["gt", "noisy"])
    p.add_argument("--timeout", type=float, default=900.0, help="seconds to wait for the episode")
    args = p.parse_args()

    request = controller_pb2.RunEpisodeRequest(
        scene_path=args.scene,
        instruction=args.instruction,
        annotation=args.annotation,
        data_dir=args.data,
        perception=args.perception,
    )
    with grpc.insecure_channel(args.controller) as channel:
        try:
            reply = controller_pb2_grpc.ControllerStub(channel).RunEpisode(request, timeout=args.timeout)
        except grpc.RpcError as exc:
            print(f"controller: {exc.code().name} {exc.details()}", file=sys.stderr)
            return 2
    g = reply.goal
    print(f"episode {reply.episode_id}")
    print(f"goal: {g.task_type}({', '.join(a for a in (g.object, g.parent, g.mrecep, g.toggle) if a)})")
    print("plan: " + "; ".join(f"{s.action}({', '.join(s.args)})" for s in reply.plan))
    outcome = "success" if reply.task_success else f"failed in {reply.failure_stage}: {reply.reason}"
    print(f"{outcome} after {reply.steps} steps, goal conditions {reply.goal_condition_success:.0%}")
    return 0 if reply.task_success else 1


if __name__ == "__main__":
    sys.exit(main())

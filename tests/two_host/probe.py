"""Run on the stranger's host (a namespace with the CA's certificate and none of its own): try
every way into the stack and the robot, print one JSON line per attempt with what happened."""

from __future__ import annotations

import json
import sys

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc


def _grpc(target: str, creds) -> str:
    ch = grpc.secure_channel(target, creds) if creds else grpc.insecure_channel(target)
    try:
        health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(), timeout=5)
        return "reached"
    except grpc.RpcError as exc:
        return f"refused: {exc.code().name}"
    finally:
        ch.close()


def _zenoh(endpoint: str, ca: str) -> str:
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/timeout_ms", "5000")
    conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(ca))
    try:
        session = zenoh.open(conf)
    except Exception as exc:  # zenoh raises its own ZError
        return f"refused: {str(exc)[:80]}"
    session.close()
    return "reached"


def main() -> int:
    ca = sys.argv[1]
    only_ca = grpc.ssl_channel_credentials(root_certificates=open(ca, "rb").read())
    attempts = {}
    for port in (50051, 50052, 50053):
        attempts[f"gRPC stack.lan:{port}, TLS without a certificate"] = _grpc(f"stack.lan:{port}", only_ca)
        attempts[f"gRPC 198.18.0.1:{port}, plaintext"] = _grpc(f"198.18.0.1:{port}", None)
    attempts["gRPC robot.lan:50054 (the controller), TLS without a certificate"] = _grpc("robot.lan:50054", only_ca)
    attempts["bus tls/stack.lan:7447 without a certificate"] = _zenoh("tls/stack.lan:7447", ca)
    attempts["bus tcp/198.18.0.1:7447, plaintext"] = _zenoh("tcp/198.18.0.1:7447", ca)
    print(json.dumps(attempts))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Generated gRPC stubs (htnlift.v1). Produced from protos/ by `make protos` (part of
`make setup`); the generated modules are not committed."""
try:
    from . import common_pb2  # noqa: F401
except ImportError as exc:  # pragma: no cover - only without generated stubs
    raise ImportError(
        "gRPC stubs are missing: run `make protos` (or `make setup`) to generate them from protos/"
    ) from exc

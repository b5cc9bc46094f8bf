"""The small shared core: bus, codec, RPC helpers, config, metrics, the ALFRED data model."""

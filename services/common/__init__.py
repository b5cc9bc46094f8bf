"""The shared core: config, bus, codec, RPC helpers, metrics, the service base, the ALFRED data
model, the formal goal and the contracts between stages. It imports nothing else of htnlift."""

"""The ALFRED-scene simulator: the world a robot would be in, driven through the agent interface.
It imports only the shared core (htnlift.common)."""

"""Running the stack on one host: the Zenoh router process, the supervisor, up/down/status.
It imports only the shared core (htnlift.common)."""

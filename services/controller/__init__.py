"""The robot side: one episode from instruction to outcome (RunEpisode). It imports the shared core,
the other services' clients, and the simulator (the agent it drives by default)."""

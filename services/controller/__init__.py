"""The robot-side agent: RunEpisode."""

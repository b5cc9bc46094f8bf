"""The vision service: semantic maps from camera frames, and their inventory. It imports the
shared core and its own modules; others reach it through htnlift.vision.client."""

"""The planner service: HTN planning under hard deadlines (in-process, Aries, PANDA). It imports
the shared core and its own modules; others reach it through htnlift.planner.client."""

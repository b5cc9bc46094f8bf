"""Measuring: the evaluation tools (replay, plan-eval, map-eval, parse-eval, eval) and the benches
that regenerate docs/. It may import anything; only the CLI imports it."""

"""`htnlift bench reliability`: the reliability suite run against real routers, services and
planners on loopback (the same tests `make test` runs), every measured figure collected, and
docs/reliability.md written from them: each hostile input tried, each fault injected, the load
held, and what was measured. Runs from a source checkout (the tests are not installed)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .reports import Headline, publish

COMMAND = "htnlift bench reliability --out docs/reliability.md"
# the reliability suite, and the reliability cases that live beside the tests of their service
TESTS = [
    "tests/reliability",
    "tests/test_codec.py",
    "tests/test_codec_compressed.py",  # issue 41: compressed arrays bounded before they are decompressed
    "tests/test_logs.py",
    "tests/test_properties.py",
    # issue 37: PANDA's resource limits, plans deeper than Python's recursion or cyclic, the plan's spelling
    "tests/test_planner_panda.py::test_a_plan_deeper_than_python_recursion_reads_and_converts_back",
    "tests/test_planner_panda.py::test_a_cyclic_or_shared_decomposition_is_an_error_not_a_crash",
    "tests/test_planner_panda.py::test_a_cyclic_tree_is_refused_by_the_verifier_format",
    "tests/test_planner_panda.py::test_a_plan_is_spelled_as_written_at_the_cost_of_its_own_names",
    "tests/test_planner_panda.py::test_a_step_a_limit_ends_is_an_error_naming_the_limit",
    "tests/test_planner_panda.py::test_the_panda_script_sets_its_limits_and_temp_dir_first",
    "tests/test_llm_service.py::test_hostile_generate_and_http_requests_are_refused_and_the_service_keeps_serving",
    "tests/test_llm_service.py::test_a_generation_stops_at_its_callers_deadline_and_the_next_call_gets_the_model",
    "tests/test_planner_service.py::test_new_domains_announced_on_the_bus_are_loaded_and_spoofed_ones_are_not",
    "tests/test_learner_pipeline.py::test_learner_service_learns_and_announces",
    "tests/test_supervisor.py",
    "tests/test_stack_episode.py::test_killing_the_planner_mid_stack_gives_a_clear_failure",
    "tests/test_stack_episode.py::test_a_service_killed_mid_episode_ends_it_with_a_report",
    "tests/test_two_host.py",  # issue 41: a stranger's namespace, the robot's link cut (root only)
]
NOT_COVERED = [
    "The long soak through the stack is a bench of its own (`htnlift bench soak`, docs/soak.md): "
    "hundreds of episodes take most of an hour here.",
    "Sixteen concurrent maximum-size requests are measured against the planner only; the other services "
    "share the same admission control (common/rpc.py) but are not measured under it.",
    "Finding 9 of issue 37 (the plan spelled from every word of the text) is measured on the planner's "
    "functions, not through PlanHDDL; finding 8 (plans deeper than Python's recursion) through the service with "
    "a hostile engine, since no planner here returns so deep a plan (PANDA's grounder runs out of memory on a "
    "walk of 600 nodes; the in-process planner bounds its depth).",
    "The OpenAI face and the authorisation policy are measured against single running services, not "
    "behind `htnlift up`; the soak with TLS and the policy on is `deploy/soak-tls.sh` (docs/soak.md).",
]


def project_root() -> Path:
    root = Path(__file__).resolve().parents[2]
    if not (root / "tests" / "reliability").is_dir():
        raise FileNotFoundError(f"the reliability suite is not here ({root / 'tests'}): run from a source checkout")
    return root


def bench_reliability(out: Path) -> dict:
    root = project_root()
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        results = Path(tmp) / "reliability.json"
        env = {**os.environ, "RELIABILITY_JSON": str(results)}
        proc = subprocess.run(
            [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *TESTS], cwd=root, env=env
        )
        if proc.returncode not in (0, 1) or not results.is_file():  # 1: some failed, reported; else: it did not run
            raise RuntimeError(f"the reliability suite did not run (pytest exit {proc.returncode}); no report written")
        data = json.loads(results.read_text())
        if not data["outcomes"]:
            raise RuntimeError("the reliability suite ran no tests; no report written")
    data["seconds"] = time.perf_counter() - start
    data["exit"] = proc.returncode
    outcomes = data["outcomes"]
    passed = sum(o == "passed" for o in outcomes.values())
    headline = Headline(
        "reliability: hostile input, faults and load",
        f"{len(data['figures'])} cases measured against real processes; {passed} of {len(outcomes)} tests pass",
        "the services on 127.0.0.1 with real planners and ALFRED data",
    )
    publish(out, render(data).splitlines(), [headline], cases=len(data["figures"]), tests=len(outcomes), passed=passed)
    return data


def render(data: dict) -> str:
    outcomes: dict[str, str] = data["outcomes"]
    passed = sum(o == "passed" for o in outcomes.values())
    lines = [
        "# Reliability: hostile input, faults and load",
        "",
        f"Regenerate with `{COMMAND}` (took {data['seconds']:.0f} s on this machine, 2 cores; run it alone). "
        "Every row is measured by a test of the suite on 127.0.0.1: most against real processes (a Zenoh "
        "router, the services as their own processes, real planners and real ALFRED data), the rest against "
        "real gRPC and HTTP servers, TLS certificates and programs inside the test's own process. "
        f"{passed} of {len(outcomes)} tests passed.",
        "",
        "| case | measured | test |",
        "| --- | --- | --- |",
    ]
    for f in data["figures"]:
        status = outcomes.get(f["test"], "?")
        mark = "" if status == "passed" else f" **{status.upper()}**"
        name = f["test"].split("::", 1)[-1]
        lines.append(f"| {_cell(f['case'])} | {_cell(f['figure'])}{mark} | `{_cell(name)}` |")
    measured = {f["test"] for f in data["figures"]}
    rest = [t for t in outcomes if t not in measured]
    if rest:
        lines += ["", "Tests with no figure of their own (fuzzing and unit cases):", ""]
        lines += [f"- `{t}`: {outcomes[t]}" for t in rest]
    failed = [t for t, o in outcomes.items() if o != "passed"]
    if failed:
        lines += ["", "## Not passing", ""] + [f"- `{t}`: {outcomes[t]}" for t in failed]
    lines += ["", "## Not covered yet", ""] + [f"- {n}" for n in NOT_COVERED]
    return "\n".join(lines) + "\n"


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")

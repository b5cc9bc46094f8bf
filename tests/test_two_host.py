"""The robot on its own host (deploy/two-host.sh): the stack in one network namespace, the
robot's controller in another, joined by veth pairs on a bridge, secured as docs/security.md
says and configured, on the robot's side, by its environment only. An episode through it ends
as the same episode in-process; a namespace with no certificate reaches nothing; a cut link
ends an episode with a report naming what could not be reached, and once the link is back the
next episode succeeds with nothing restarted."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from htnlift.common.rpc import dead_link_s
from htnlift.evaluation.two_host import TwoHostLab, usable

from .alfred import ALFRED_ROOT, VALID_SEEN, needs_alfred
from .helpers import PROJECT_ROOT, ensure_trained_parser, learned_domains, run_cli

SCENE = VALID_SEEN / "pick_and_place_simple-Book-None-SideTable-329" / "trial_T20190908_050633_745514"
INSTRUCTION = "Place book on right bedside table"
RUN = ("run", "--scene", str(SCENE), "--json", INSTRUCTION)
REPORT_S = 1.0  # the report: robot controller to operator terminal, over its loopback, on a loaded machine

if usable() and os.environ.get("CI"):  # CI runs as root from a checkout: a skip there would hide the test
    raise RuntimeError(f"the two-host test cannot run on CI: {usable()}")
pytestmark = [
    needs_alfred,
    pytest.mark.skipif(bool(usable()), reason=usable() or "usable"),
    pytest.mark.timeout(1200),
    pytest.mark.xdist_group("two_host"),
]


def _run_json(p: subprocess.CompletedProcess) -> dict:
    assert "{" in p.stdout, (p.stdout[-2000:], p.stderr[-2000:])
    out = json.loads(p.stdout[p.stdout.index("{") :])
    out.pop("png")
    return out


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    ensure_trained_parser()
    learned_domains()
    lab = TwoHostLab(tmp_path_factory.mktemp("two-host"), ALFRED_ROOT)
    try:
        lab.open()
        yield lab
    finally:
        lab.close()
        assert lab.namespaces() == [], "two-host.sh down left namespaces"
        assert not list(Path("/etc/netns").glob(f"{lab.prefix}*")), "two-host.sh down left hosts files"


def test_an_episode_across_two_hosts_secured_ends_as_in_process(lab, measured):
    t0 = time.monotonic()
    there = _run_json(lab.operator(*RUN))
    took = time.monotonic() - t0
    p = run_cli(["run", INSTRUCTION, "--scene", str(SCENE), "--in-process", "--json"], 600)
    here = _run_json(p)
    assert there == here
    assert there["success"], there
    robot = lab.robot_process()
    assert not robot["torch"], "the robot's controller loaded torch: it reads the map over the bus"
    measured(
        "an episode from the robot's namespace through the secured stack's",
        f"{len(there['actions'])} actions as in-process, {took:.1f} s",
    )


def test_a_host_without_a_certificate_reaches_nothing(lab, measured):
    probe = PROJECT_ROOT / "tests" / "two_host" / "probe.py"
    p = lab.sh(
        "exec", "stranger", sys.executable, str(probe), str(lab.root / "stranger-certs" / "ca.pem"), timeout_s=120
    )
    attempts = json.loads(p.stdout.strip().splitlines()[-1])
    reached = [what for what, outcome in attempts.items() if not outcome.startswith("refused")]
    assert reached == [], attempts
    measured("a third namespace with the CA's certificate and none of its own", f"{len(attempts)} ways in, all refused")


def test_a_cut_link_ends_the_episode_with_a_report_and_the_next_one_succeeds(lab, measured):
    # noisy perception: its frames are the largest and its episodes the longest; the cut, once
    # 8 kB have gone out (the connections' handshakes, the first frames), lands mid-episode (at
    # 30 kB, a warm episode two seconds long had once all it needed before the cut). Twice: each cut episode's map stays in vision
    # (its reset cannot reach it), and two such, a robot's quota, refused the next episode's
    # frames until the controller freed them before it
    # the report comes once the retry budget (the robot's) is spent, counted from the first request
    # the link left unanswered, however many calls and services find it dead after it (the free-map
    # retries, Begin and the reads had each spent a budget of their own: 21 s); that request began
    # at most the robot's call keepalive after the cut. Not at a call's own deadline (an LLM call's
    # 300 s: a cut during it reported after 53 s)
    robot = lab.robot_config()
    assert robot.call_keepalive_s, "robot.env sets no call keepalive"
    budget = robot.vision.retry_s + dead_link_s(robot.call_keepalive_s)
    took = []
    for _ in range(2):
        report, ended, err = lab.cut_mid_episode((*RUN[:-1], "--perception", "noisy", INSTRUCTION))
        assert lab.last_outage_s is not None, "the robot's controller logged no outage after the cut"
        # the report reaches the operator as the budget ends: printed before the picture is drawn
        assert lab.last_outage_s < robot.vision.retry_s + REPORT_S, (
            f"reported {lab.last_outage_s:.1f} s after the first unanswered request ({ended:.1f} s after the cut); "
            f"the budget is {robot.vision.retry_s:g} s; the report: {report['reason']}; the robot logged:\n"
            + "\n".join(lab.last_cut_log)
        )
        assert not report["success"], report
        assert re.match(r"(llm|vision|planner) service: ", report["reason"]), report[
            "reason"
        ]  # what it could not reach
        assert "Traceback" not in err
        assert ended < budget, (
            f"the cut-link episode took {ended:.0f} s to report; the retry budget and a keepalive are {budget:g} s"
        )
        took.append(ended)
    t0 = time.monotonic()
    again = _run_json(lab.operator(*RUN))
    assert again["success"], again
    measured(
        "the robot's link cut mid-episode (8 kB sent), twice, then restored",
        f"reported {took[0]:.1f} s and {took[1]:.1f} s after the cuts ({lab.last_outage_s:.1f} s after the last one's first unanswered request) ('{report['reason'][:80]}'); the next "
        f"episode succeeded in {time.monotonic() - t0:.1f} s, nothing restarted",
    )

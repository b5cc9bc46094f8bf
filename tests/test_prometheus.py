"""Monitoring against a real Prometheus (Debian's `prometheus` package, a process on 127.0.0.1):
it scrapes the running planner service with the project's own scrape configuration, and its
answers about `htnlift_planner_search_seconds` agree with what the requests did. The alert rules
pass `promtool check` and their unit tests; the configurations name every service's port."""

from __future__ import annotations

import bisect
import json
import math
import shutil
import subprocess
import urllib.parse
import urllib.request
from collections import Counter
from pathlib import Path

import grpc
import pytest
import yaml

from htnlift.common.alfred import load_ontology
from htnlift.common.config import SERVICE_NAMES, load_config
from htnlift.common.goal import FormalGoal
from htnlift.common.pb import planner_pb2, planner_pb2_grpc
from htnlift.planner import engine
from htnlift.sim.oracle import Oracle

from .alfred import ALFRED_ROOT, first_of, needs_alfred, world_of
from .helpers import spawn, start_prometheus, stop, wait_serving, wait_until, write_stack_config
from .planner_domains import write_domains

PROM_DIR = Path(__file__).resolve().parents[1] / "deploy" / "prometheus"
PROMETHEUS = shutil.which("prometheus")
PROMTOOL = shutil.which("promtool")
needs_promtool = pytest.mark.skipif(PROMTOOL is None, reason="promtool missing: apt-get install prometheus")
needs_prometheus = pytest.mark.skipif(PROMETHEUS is None, reason="prometheus missing: apt-get install prometheus")
CFG = load_config(None, env={})


def _promtool(*args: str) -> str:
    out = subprocess.run([PROMTOOL, *args], capture_output=True, text=True, timeout=60, cwd=PROM_DIR)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout


@needs_promtool
def test_promtool_checks_the_configurations_and_the_rules():
    for config in ("prometheus.yml", "host.yml", "prometheus-tls.yml", "host-tls.yml"):
        _promtool("check", "config", "--syntax-only", config)
    said = _promtool("check", "rules", "alerts.yml")
    assert "4 rules found" in said


@needs_promtool
def test_alert_rules_unit_tests():
    _promtool("test", "rules", "alerts.test.yml")


def test_alert_budget_is_the_planner_default_deadline():
    rules = {r["alert"]: r for g in yaml.safe_load((PROM_DIR / "alerts.yml").read_text())["groups"] for r in g["rules"]}
    p99 = rules["HtnliftPlannerSearchP99OverBudget"]["expr"]
    assert p99.strip().endswith(f"> {CFG.planner.timeout_s:g}")
    names = {m._name for m in (engine.SEARCH_SECONDS, engine.TIMEOUTS, engine.OVERRUNS)}
    used = " ".join(r["expr"] for r in rules.values())
    assert all(n in used for n in names)


@pytest.mark.parametrize(
    "config,host",
    [("prometheus.yml", None), ("host.yml", "127.0.0.1"), ("prometheus-tls.yml", None), ("host-tls.yml", "127.0.0.1")],
)
def test_scrape_configurations_name_every_service(config, host):
    prom = yaml.safe_load((PROM_DIR / config).read_text())
    assert prom["rule_files"] == ["alerts.yml"]
    targets = {}
    for job in prom["scrape_configs"]:
        assert job["job_name"].startswith("htnlift-") and job.get("metrics_path", "/metrics") == "/metrics"
        if "tls" in config:  # tls.enabled: /metrics is HTTPS and asks for a client certificate
            assert job["scheme"] == "https" and set(job["tls_config"]) == {"ca_file", "cert_file", "key_file"}
        for sc in job["static_configs"]:
            for t in sc["targets"]:
                name, port = t.split(":")
                targets[sc["labels"]["service"]] = (name, int(port))
    assert targets == {n: (host or n, CFG.service(n).metrics_port) for n in SERVICE_NAMES}


def _query(port: int, expr: str) -> list:
    url = f"http://127.0.0.1:{port}/api/v1/query?query={urllib.parse.quote(expr)}"
    body = json.load(urllib.request.urlopen(url, timeout=5))
    assert body["status"] == "success", body
    return body["data"]["result"]


@pytest.fixture
def planner_and_prometheus(tmp_path):
    ont = load_ontology(ALFRED_ROOT)
    write_domains(tmp_path / "domains" / "v1", ont, hard=True)
    path, cfg = write_stack_config(
        tmp_path, planner={"domains": str(tmp_path / "domains" / "v1"), "max_concurrent": 2, "timeout_s": 5}
    )
    # the project's host configuration, pointed at this test's planner and scraping every second
    prom = yaml.safe_load((PROM_DIR / "host.yml").read_text())
    prom["global"] = {"scrape_interval": "1s", "evaluation_interval": "1s"}
    prom["rule_files"] = [str(PROM_DIR / "alerts.yml")]
    for job in prom["scrape_configs"]:
        for sc in job["static_configs"]:
            service = sc["labels"]["service"]
            sc["targets"] = [f"127.0.0.1:{cfg.service(service).metrics_port}"]
    router = spawn(["router"], path, log=tmp_path / "router.log")
    planner = spawn(["serve", "planner"], path, log=tmp_path / "planner.log")
    server, port = start_prometheus(tmp_path, prom)
    try:
        wait_serving(cfg.planner.target, planner, timeout_s=60)
        wait_until(lambda: _ready(port), 30, "prometheus ready")
        with grpc.insecure_channel(cfg.planner.target) as ch:
            yield planner_pb2_grpc.PlannerStub(ch), port
    finally:
        server.terminate()
        server.wait(10)
        stop(planner)
        stop(router)


@needs_prometheus
def test_prometheus_scrapes_metrics_over_mutual_tls_with_the_tls_configuration(tmp_path):
    """Review of issue 37, finding 7: with tls.enabled, /metrics is mutual TLS and the plain
    scrape configurations could not read it (every service looked down)."""
    from htnlift.common.config import TlsConfig
    from htnlift.common.metrics import start_metrics
    from htnlift.stack.certs import make_certificates

    certs = tmp_path / "certs"
    made = make_certificates(certs, ["stack", "prometheus"], [], days=2)
    stack = made["stack"]
    tls = TlsConfig(
        enabled=True, ca_file=str(certs / "ca.pem"), cert_file=str(stack), key_file=str(stack.with_suffix(".key"))
    )
    metrics, metrics_port = start_metrics("127.0.0.1", 0, tls)
    prom = yaml.safe_load((PROM_DIR / "host-tls.yml").read_text())
    prom["global"] = {"scrape_interval": "1s", "evaluation_interval": "1s"}
    prom["rule_files"] = []
    job = prom["scrape_configs"][0]
    job["static_configs"][0]["targets"] = [f"127.0.0.1:{metrics_port}"]
    job["tls_config"] = {k: v.replace("/etc/htnlift-prometheus/tls", str(certs)) for k, v in job["tls_config"].items()}
    prom["scrape_configs"] = [job]
    server, port = start_prometheus(tmp_path, prom)
    try:
        wait_until(lambda: _ready(port), 20, "prometheus ready")
        up = lambda: [r["value"][1] for r in _query(port, f'up{{job="{job["job_name"]}"}}')]  # noqa: E731
        wait_until(lambda: up() == ["1"], 15, "the scrape over mutual TLS up")
    finally:
        server.terminate()
        server.wait(10)
        metrics.shutdown()


def _ready(port: int) -> bool:
    try:
        return urllib.request.urlopen(f"http://127.0.0.1:{port}/-/ready", timeout=1).status == 200
    except OSError:
        return False


def _request(task_type: str, timeout_s: float) -> planner_pb2.PlanRequest:
    traj = first_of(task_type, lambda t: not t.pddl_params.object_sliced)
    goal = FormalGoal.from_trajectory(traj)
    scene = Oracle(world_of(traj), goal).scene_description()
    return planner_pb2.PlanRequest(
        goal=goal.to_proto(), scene=scene.to_proto(), timeout_s=timeout_s, backend="inprocess"
    )


@needs_alfred
@needs_prometheus
def test_prometheus_counts_and_p99_agree_with_the_requests(planner_and_prometheus):
    stub, port = planner_and_prometheus
    easy = _request("pick_and_place_simple", 5.0)
    hard = _request("pick_cool_then_place_in_recep", 0.4)  # searches that can only time out
    answers = [stub.Plan(easy, timeout=30) for _ in range(12)] + [stub.Plan(hard, timeout=30) for _ in range(3)]
    did = Counter((a.backend, a.domain, planner_pb2.PlanOutcome.Name(a.outcome)) for a in answers)
    assert did[("inprocess", "pick_and_place_simple", "PLAN")] == 12
    assert did[("inprocess", "pick_cool_then_place_in_recep", "TIMEOUT")] == 3

    total = 'sum(htnlift_planner_search_seconds_count{job="htnlift-planner"})'
    wait_until(lambda: (r := _query(port, total)) and float(r[0]["value"][1]) == len(answers), 30, "a scrape")
    by = _query(port, "sum by (backend, domain, outcome) (htnlift_planner_search_seconds_count)")
    seen = {(r["metric"]["backend"], r["metric"]["domain"], r["metric"]["outcome"]): float(r["value"][1]) for r in by}
    assert seen == {k: float(v) for k, v in did.items()}
    timeouts = _query(port, "sum by (domain) (htnlift_planner_timeouts_total)")
    assert {r["metric"]["domain"]: float(r["value"][1]) for r in timeouts} == {"pick_cool_then_place_in_recep": 3.0}

    # p99 by histogram_quantile: in the bucket that holds the requests' own p99
    p99 = float(
        _query(port, "histogram_quantile(0.99, sum by (le) (htnlift_planner_search_seconds_bucket))")[0]["value"][1]
    )
    seconds = sorted(a.search_seconds for a in answers)
    true_p99 = seconds[min(len(seconds) - 1, math.ceil(0.99 * len(seconds)) - 1)]
    bounds = [0.0, *engine.SEARCH_SECONDS._upper_bounds]
    i = bisect.bisect_left(bounds, true_p99)
    assert bounds[i - 1] <= p99 <= bounds[i], (p99, true_p99, bounds[i - 1 : i + 1])
    up = _query(port, 'up{job="htnlift-planner"}')
    assert float(up[0]["value"][1]) == 1.0

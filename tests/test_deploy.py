"""deploy/ cannot run here (no Docker engine): check that every service, port, metric path and
address it names agrees with the code's configuration."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from htnlift.common.config import SERVICE_NAMES, load_config

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
CFG = load_config(None, env={})
ROUTER_PORT = int(CFG.router.listen[0].rsplit(":", 1)[1])


def _k8s_docs():
    docs = []
    for f in sorted((DEPLOY / "k8s").glob("*.yaml")):
        docs += [d for d in yaml.safe_load_all(f.read_text()) if d]
    return docs


def test_compose_services_ports_and_health():
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())["services"]
    assert set(SERVICE_NAMES) | {"zenoh", "prometheus"} <= set(compose)
    assert compose["zenoh"]["image"].startswith("eclipse/zenoh:")
    assert f"tcp/0.0.0.0:{ROUTER_PORT}" in compose["zenoh"]["command"]
    for name in SERVICE_NAMES:
        svc, cfg = compose[name], CFG.service(name)
        assert svc["restart"] == "unless-stopped"
        assert svc["build"]["target"] == name
        assert svc["healthcheck"]["test"] == ["CMD", "htnlift", "health", name]
        assert svc["environment"][f"HTNLIFT_{name.upper()}__HOST"] == "0.0.0.0"
        published = {int(p.rsplit(":", 1)[1]) for p in svc["ports"]}
        assert published == {cfg.grpc_port, cfg.metrics_port}
        assert all(p.startswith("127.0.0.1:") for p in svc["ports"])  # loopback unless configured
    for dep in ("llm", "vision", "planner"):
        assert (
            compose["controller"]["environment"][f"HTNLIFT_{dep.upper()}__ADDRESS"]
            == f"{dep}:{CFG.service(dep).grpc_port}"
        )


def test_prometheus_scrapes_every_metrics_endpoint():
    prom = yaml.safe_load((DEPLOY / "prometheus.yml").read_text())
    targets = {}
    for job in prom["scrape_configs"]:
        assert job.get("metrics_path", "/metrics") == "/metrics"
        for sc in job["static_configs"]:
            for t in sc["targets"]:
                host, port = t.split(":")
                targets[host] = int(port)
    assert targets == {n: CFG.service(n).metrics_port for n in SERVICE_NAMES}


def test_dockerfile_targets():
    text = (DEPLOY / "docker" / "Dockerfile").read_text()
    assert f"HTNLIFT_BUS__CONNECT=tcp/zenoh:{ROUTER_PORT}" in text
    for name in SERVICE_NAMES:
        cfg = CFG.service(name)
        stage = re.search(rf"FROM base AS {name}\n(.*?)(?=\nFROM |\Z)", text, re.S)
        assert stage, name
        body = stage.group(1)
        assert f"EXPOSE {cfg.grpc_port} {cfg.metrics_port}" in body
        assert f'CMD ["htnlift", "serve", "{name}"]' in body
        assert f'"htnlift", "health", "{name}"' in body
        assert f"HTNLIFT_{name.upper()}__HOST=0.0.0.0" in body


def test_k8s_deployments_services_and_autoscalers():
    docs = _k8s_docs()
    by_kind = {}
    for d in docs:
        by_kind.setdefault(d["kind"], {})[d["metadata"]["name"]] = d
    assert set(SERVICE_NAMES) | {"zenoh"} <= set(by_kind["Deployment"]) and set(SERVICE_NAMES) | {"zenoh"} <= set(
        by_kind["Service"]
    )
    for name in SERVICE_NAMES:
        cfg = CFG.service(name)
        pod = by_kind["Deployment"][name]["spec"]["template"]
        (container,) = pod["spec"]["containers"]
        ports = {p["name"]: p["containerPort"] for p in container["ports"]}
        assert ports == {"grpc": cfg.grpc_port, "metrics": cfg.metrics_port}
        assert container["args"] == ["htnlift", "serve", name]
        assert container["readinessProbe"]["grpc"]["port"] == cfg.grpc_port
        ann = pod["metadata"]["annotations"]
        assert ann["prometheus.io/port"] == str(cfg.metrics_port) and ann["prometheus.io/path"] == "/metrics"
        env = {e["name"]: e["value"] for e in container["env"]}
        assert env["HTNLIFT_BUS__CONNECT"] == f"tcp/zenoh:{ROUTER_PORT}"
        svc_ports = {p["name"]: p["port"] for p in by_kind["Service"][name]["spec"]["ports"]}
        assert svc_ports == {"grpc": cfg.grpc_port, "metrics": cfg.metrics_port}
    assert by_kind["Service"]["zenoh"]["spec"]["ports"][0]["port"] == ROUTER_PORT
    hpas = by_kind["HorizontalPodAutoscaler"]
    assert {h["spec"]["scaleTargetRef"]["name"] for h in hpas.values()} == {"planner", "llm"}


@pytest.mark.parametrize("name", SERVICE_NAMES)
def test_health_command_matches_service(name, tmp_path):
    # the probe the images use is a real subcommand of the CLI
    from htnlift.cli import _parser

    args = _parser().parse_args(["health", name])
    assert args.command == "health" and args.service == name


def test_grafana_dashboard_plots_the_planner_metrics():
    import json

    from htnlift.planner import engine

    dash = json.loads((DEPLOY / "grafana" / "planner-dashboard.json").read_text())
    exprs = " ".join(t["expr"] for p in dash["panels"] for t in p["targets"])
    for metric in (engine.SEARCH_SECONDS, engine.TIMEOUTS, engine.ERRORS, engine.OVERRUNS, engine.INFLIGHT):
        name = metric._name
        assert name in exprs, name
    assert "htnlift_planner_search_seconds_bucket" in exprs

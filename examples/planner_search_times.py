"""Read the planner's search times from Prometheus' HTTP API: searches, timeouts and the p50
and p99 search time per backend and domain, from `htnlift_planner_search_seconds`.

    python examples/planner_search_times.py [--prometheus http://127.0.0.1:9090] [--window 1h]

Without --window the figures are totals since each planner process started (a series appears
with its first search, so a rate over a window misses that search); with it, the increase over
the window. Prometheus must scrape the planner (deploy/prometheus/host.yml does)."""

from __future__ import annotations

import argparse
import json
import sys
import urllib.parse
import urllib.request


def query(base: str, expr: str) -> list[dict]:
    url = f"{base.rstrip('/')}/api/v1/query?query={urllib.parse.quote(expr)}"
    with urllib.request.urlopen(url, timeout=10) as reply:
        body = json.load(reply)
    if body.get("status") != "success":
        raise RuntimeError(f"Prometheus refused {expr!r}: {body.get('error', body)}")
    return body["data"]["result"]


def by_series(result: list[dict]) -> dict[tuple[str, str], float]:
    return {(r["metric"].get("backend", ""), r["metric"].get("domain", "")): float(r["value"][1]) for r in result}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--prometheus", default="http://127.0.0.1:9090", help="Prometheus' base URL")
    p.add_argument("--window", default="", help="a PromQL duration (e.g. 1h): the figures of that range only")
    args = p.parse_args()

    over = (lambda series: f"increase({series}[{args.window}])") if args.window else (lambda series: series)
    metric = "htnlift_planner_search_seconds"
    searches = by_series(query(args.prometheus, f"sum by (backend, domain) ({over(metric + '_count')})"))
    timeouts = by_series(query(args.prometheus, f"sum by (backend, domain) ({over('htnlift_planner_timeouts_total')})"))
    quantile = lambda q: by_series(  # noqa: E731
        query(args.prometheus, f"histogram_quantile({q}, sum by (le, backend, domain) ({over(metric + '_bucket')}))")
    )
    p50, p99 = quantile(0.5), quantile(0.99)
    if not any(searches.values()):
        print("no planner searches" + (f" in the last {args.window}" if args.window else ""))
        return 1
    print(f"{'backend':10} {'domain':40} {'searches':>8} {'timeouts':>8} {'p50 s':>7} {'p99 s':>7}")
    for key in sorted(searches):
        backend, domain = key
        print(
            f"{backend:10} {domain:40} {searches[key]:8.0f} {timeouts.get(key, 0.0):8.0f}"
            f" {p50.get(key, float('nan')):7.3f} {p99.get(key, float('nan')):7.3f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

# promtool test rules deploy/prometheus/alerts.test.yml
rule_files: ["alerts.yml"]
evaluation_interval: 1m
tests:
  # 10% of aries's searches time out, none of inprocess's: only aries alerts, after 5 minutes.
  - interval: 1m
    input_series:
      - series: 'htnlift_planner_timeouts_total{backend="aries",domain="pick_cool_then_place_in_recep"}'
        values: "0+6x30"
      - series: 'htnlift_planner_search_seconds_count{backend="aries",domain="pick_cool_then_place_in_recep",outcome="TIMEOUT"}'
        values: "0+6x30"
      - series: 'htnlift_planner_search_seconds_count{backend="aries",domain="pick_and_place_simple",outcome="PLAN"}'
        values: "0+54x30"
      - series: 'htnlift_planner_search_seconds_count{backend="inprocess",domain="pick_and_place_simple",outcome="PLAN"}'
        values: "0+60x30"
      - series: 'htnlift_planner_timeouts_total{backend="inprocess",domain="pick_and_place_simple"}'
        values: "0x30"
    alert_rule_test:
      - eval_time: 3m
        alertname: HtnliftPlannerTimeoutsRising
        exp_alerts: []
      - eval_time: 20m
        alertname: HtnliftPlannerTimeoutsRising
        exp_alerts:
          - exp_labels: {severity: warning, backend: aries}
            exp_annotations: {summary: "planner aries: 10% of searches time out"}
  # every search between 5 and 10 s: p99 over budget after 10 minutes; fast searches never alert
  - interval: 1m
    input_series:
      - series: 'htnlift_planner_search_seconds_bucket{backend="panda",domain="d",outcome="TIMEOUT",le="5"}'
        values: "0x30"
      - series: 'htnlift_planner_search_seconds_bucket{backend="panda",domain="d",outcome="TIMEOUT",le="10"}'
        values: "0+10x30"
      - series: 'htnlift_planner_search_seconds_bucket{backend="panda",domain="d",outcome="TIMEOUT",le="+Inf"}'
        values: "0+10x30"
      - series: 'htnlift_planner_search_seconds_bucket{backend="inprocess",domain="d",outcome="PLAN",le="0.01"}'
        values: "0+10x30"
      - series: 'htnlift_planner_search_seconds_bucket{backend="inprocess",domain="d",outcome="PLAN",le="+Inf"}'
        values: "0+10x30"
    alert_rule_test:
      - eval_time: 5m
        alertname: HtnliftPlannerSearchP99OverBudget
        exp_alerts: []
      - eval_time: 25m
        alertname: HtnliftPlannerSearchP99OverBudget
        exp_alerts:
          - exp_labels: {severity: warning, backend: panda}
            exp_annotations: {summary: "planner panda: search p99 9.95s is over the 5 s budget"}
  - interval: 1m
    input_series:
      - series: 'htnlift_planner_overruns_total{backend="panda"}'
        values: "0 0 1 1 1"
    alert_rule_test:
      - eval_time: 1m
        alertname: HtnliftPlannerOverrun
        exp_alerts: []
      - eval_time: 3m
        alertname: HtnliftPlannerOverrun
        exp_alerts:
          - exp_labels: {severity: critical, backend: panda}
            exp_annotations: {summary: "planner panda: a search outlived its deadline"}
  - interval: 15s
    input_series:
      - series: 'up{job="htnlift-planner",service="planner",instance="127.0.0.1:9103"}'
        values: "1 1 0 0 0 0 0 0 0"
      - series: 'up{job="htnlift-llm",service="llm",instance="127.0.0.1:9101"}'
        values: "1 1 1 1 1 1 1 1 1"
    alert_rule_test:
      - eval_time: 1m
        alertname: HtnliftServiceDown
        exp_alerts: []
      - eval_time: 2m
        alertname: HtnliftServiceDown
        exp_alerts:
          - exp_labels: {severity: critical, job: htnlift-planner, service: planner, instance: "127.0.0.1:9103"}
            exp_annotations: {summary: "planner (127.0.0.1:9103) has not answered a scrape for a minute"}

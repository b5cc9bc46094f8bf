# Alerts on the planner's searches and on every service being scraped. Checked with
# `promtool check rules` and unit-tested with `promtool test rules alerts.test.yml` (make test).
groups:
  - name: htnlift-planner
    rules:
      # More than 5% of a backend's searches killed at their deadline over 10 minutes.
      - alert: HtnliftPlannerTimeoutsRising
        expr: |
          sum by (backend) (rate(htnlift_planner_timeouts_total[10m]))
            / sum by (backend) (rate(htnlift_planner_search_seconds_count[10m])) > 0.05
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "planner {{ $labels.backend }}: {{ $value | humanizePercentage }} of searches time out"
      # The p99 search time over the planner's default deadline (planner.timeout_s, 5 s).
      - alert: HtnliftPlannerSearchP99OverBudget
        expr: |
          histogram_quantile(0.99, sum by (le, backend) (rate(htnlift_planner_search_seconds_bucket[10m]))) > 5
        for: 10m
        labels: {severity: warning}
        annotations:
          summary: "planner {{ $labels.backend }}: search p99 {{ $value | humanizeDuration }} is over the 5 s budget"
      # A search outliving its deadline by more than a second: a backend that cannot be stopped.
      - alert: HtnliftPlannerOverrun
        expr: increase(htnlift_planner_overruns_total[10m]) > 0
        labels: {severity: critical}
        annotations:
          summary: "planner {{ $labels.backend }}: a search outlived its deadline"
  - name: htnlift-services
    rules:
      - alert: HtnliftServiceDown
        expr: up{job=~"htnlift-.*"} == 0
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "{{ $labels.service }} ({{ $labels.instance }}) has not answered a scrape for a minute"

"""Write the monitoring component's copies of the alert rules and dashboard from their sources.

kustomize refuses files outside a kustomization's directory, so the component carries generated
copies: ``prometheusrule.yaml`` wraps ``deploy/prometheus/alerts.yml`` in a PrometheusRule, and
``chorus-dashboard.json`` is ``deploy/grafana/dashboards/chorus.json`` byte for byte. Run after
editing either source; tests/deploy/test_deploy_manifests.py checks that the copies agree.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

HERE = Path(__file__).resolve().parent
DEPLOY = HERE.parents[2]
ALERTS = DEPLOY / "prometheus" / "alerts.yml"
DASHBOARD = DEPLOY / "grafana" / "dashboards" / "chorus.json"
RULE = HERE / "prometheusrule.yaml"
DASHBOARD_COPY = HERE / "chorus-dashboard.json"
HEADER = (
    "# Generated from deploy/prometheus/alerts.yml by generate.py beside this file: do not edit.\n"
)


def prometheus_rule() -> dict[str, Any]:
    """The PrometheusRule whose groups are exactly alerts.yml's."""
    return {
        "apiVersion": "monitoring.coreos.com/v1",
        "kind": "PrometheusRule",
        "metadata": {
            "name": "chorus",
            "labels": {"app.kubernetes.io/name": "chorus", "release": "kube-prometheus-stack"},
        },
        "spec": {"groups": yaml.safe_load(ALERTS.read_text())["groups"]},
    }


def main() -> None:
    RULE.write_text(HEADER + yaml.safe_dump(prometheus_rule(), sort_keys=False, width=100))
    DASHBOARD_COPY.write_bytes(DASHBOARD.read_bytes())


if __name__ == "__main__":
    main()

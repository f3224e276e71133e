"""deploy/: Kubernetes manifests, Prometheus config and rules, Grafana provisioning, compose stack.

Everything is checked offline: Kubernetes objects against the schemas `kubernetes-validate` ships
(strict: unknown fields are errors), the ServiceMonitor custom resource against the Prometheus
Operator's own CRD schema as generated into `cloudcoil-models-prometheus-operator`, Prometheus files
with `promtool`, and every metric name a dashboard panel or a rule queries against what a real
running server (and the `chorus drive` exporter) actually exports on /metrics.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import subprocess
from pathlib import Path
from typing import Any

import httpx
import kubernetes_validate
import pytest
import yaml
from prometheus_client.parser import text_string_to_metric_families
from pydantic import SecretStr

from tests import REPO_ROOT
from tests.deploy.test_dockerfile import (
    DRIVE_TARGET,
    dockerfile_stage,
    final_stage,
    flag_value,
    inherited,
)
from tests.service_fixtures import build_test_bundle, free_port, running_server

DEPLOY = REPO_ROOT / "deploy"
K8S = DEPLOY / "k8s"
MONITORING = K8S / "components" / "monitoring"
PROMETHEUS = DEPLOY / "prometheus"
GRAFANA = DEPLOY / "grafana"
DASHBOARD = GRAFANA / "dashboards" / "chorus.json"

KUBERNETES_VERSION = "1.31.0"
"""A release kubernetes-validate ships schemas for, and one every maintained cluster serves."""

PROMETHEUS_SYNTHETIC_METRICS = frozenset({"up"})
"""Series Prometheus writes itself for each scrape target, not exported by any /metrics."""
PROMETHEUS_TARGET_LABELS = frozenset({"job", "namespace"})
"""Labels Prometheus adds to every scraped series (``job``; on Kubernetes the operator's
``namespace``), not exported by any /metrics."""

_PROMQL_KEYWORDS = frozenset(
    {"by", "without", "on", "ignoring", "group_left", "group_right", "bool"}
    | {"and", "or", "unless", "offset", "inf", "nan"}
)
# Not preceded by a digit or `$`: keeps the `m` of `5m` and Grafana variables out.
_PROMQL_NAME = re.compile(r"(?<![A-Za-z0-9_:.$])[A-Za-z_:][A-Za-z0-9_:]*")
_PROMQL_SELECTOR = re.compile(r"([A-Za-z_:][A-Za-z0-9_:]*)\s*\{([^}]*)\}")
_PROMQL_MATCHER = re.compile(r'(\w+)\s*(=~|!~|!=|=)\s*"((?:[^"\\]|\\.)*)"')
_PROMQL_GROUPING = re.compile(r"\b(?:by|without|on|ignoring|group_left|group_right)\s*\([^)]*\)")


def _yaml(path: Path) -> Any:
    return yaml.safe_load(path.read_text())


# --- PromQL helpers -----------------------------------------------------------------------------


def promql_metric_names(expr: str) -> set[str]:
    """Metric (and recording-rule) names an expression selects, ignoring functions and keywords.

    Label matchers, range/offset durations, grouping clauses and strings are removed first, so
    what is left are selectors, function calls, operators and numbers.
    """
    text = re.sub(r'"(?:[^"\\]|\\.)*"', '""', expr)
    text = re.sub(r"\{[^}]*\}", " ", text)
    text = re.sub(r"\[[^\]]*\]", " ", text)
    text = _PROMQL_GROUPING.sub(" ", text)
    names: set[str] = set()
    for match in _PROMQL_NAME.finditer(text):
        is_call = text[match.end() :].lstrip().startswith("(")
        if not is_call and match.group(0).lower() not in _PROMQL_KEYWORDS:
            names.add(match.group(0))
    return names


def promql_label_matchers(expr: str) -> set[tuple[str, str, str, str]]:
    """(metric, label, operator, value) of every label matcher written next to a metric name."""
    found: set[tuple[str, str, str, str]] = set()
    for metric, matchers in _PROMQL_SELECTOR.findall(expr):
        for label, operator, value in _PROMQL_MATCHER.findall(matchers):
            found.add((metric, label, operator, value))
    return found


def promql_grouping_labels(expr: str) -> set[str]:
    """Label names of every `by (…)` / `without (…)` / `on (…)` … clause."""
    labels: set[str] = set()
    for clause in _PROMQL_GROUPING.findall(expr):
        inside = clause[clause.index("(") + 1 : -1]
        labels.update(filter(None, (label.strip() for label in inside.split(","))))
    return labels


def test_promql_helpers_find_selectors_not_functions_labels_or_durations() -> None:
    expr = (
        'histogram_quantile(0.99, sum by (le, endpoint) (rate(foo_bucket{model=~"$m",x="a,b"}'
        "[$__rate_interval]))) / ignoring(x) bar:ratio_5m > 0.1 and on() up offset 5m"
    )
    assert promql_metric_names(expr) == {"foo_bucket", "bar:ratio_5m", "up"}
    assert promql_label_matchers(expr) == {
        ("foo_bucket", "model", "=~", "$m"),
        ("foo_bucket", "x", "=", "a,b"),
    }
    assert promql_grouping_labels(expr) == {"le", "endpoint", "x"}


def dashboard_expressions() -> list[str]:
    dashboard = json.loads(DASHBOARD.read_text())
    exprs = [t["expr"] for p in dashboard["panels"] for t in p.get("targets", [])]
    for variable in dashboard["templating"]["list"]:
        if variable["type"] != "query":
            continue  # the datasource picker
        # `label_values(selector, label)` is Grafana's, not PromQL: keep just the selector.
        query = variable["query"]["query"]
        exprs.append(re.sub(r"label_values\((.+?)\s*,\s*\w+\)$", r"\1", query))
    return exprs


def rule_groups() -> list[dict[str, Any]]:
    groups: list[dict[str, Any]] = _yaml(PROMETHEUS / "alerts.yml")["groups"]
    return groups


def rule_expressions() -> list[str]:
    return [rule["expr"] for group in rule_groups() for rule in group["rules"]]


def recorded_names() -> set[str]:
    return {
        rule["record"] for group in rule_groups() for rule in group["rules"] if "record" in rule
    }


# --- Kubernetes ---------------------------------------------------------------------------------

_NOT_OBJECTS = {"kustomization.yaml", "deployment-patch.yaml"}
K8S_FILES = sorted(p for p in K8S.rglob("*.yaml") if p.name not in _NOT_OBJECTS)


def _validate_operator_resource(document: dict[str, Any]) -> None:
    """Validate a Prometheus Operator resource (ServiceMonitor, PrometheusRule) against its CRD
    schema, strictly (unknown fields fail too).

    The pydantic models are generated from the CRD's openAPIV3Schema, so patterns, enums, types
    and required fields are the operator's own. Pydantic drops fields it does not know, so a
    lossless round trip is what proves there were none.
    """
    prometheus_operator = pytest.importorskip(
        "cloudcoil.models.prometheus_operator.v1",
        reason="ServiceMonitor schema ships in cloudcoil-models-prometheus-operator (dev extra)",
    )
    model = getattr(prometheus_operator, document["kind"]).model_validate(document)
    assert model.model_dump(by_alias=True, exclude_unset=True) == document, "unknown fields"


@pytest.mark.parametrize("path", K8S_FILES, ids=lambda p: str(p.relative_to(K8S)))
def test_manifest_validates_against_its_schema(path: Path) -> None:
    for document in yaml.safe_load_all(path.read_text()):
        _validate(document)


def _validate(document: dict[str, Any]) -> None:
    if document["apiVersion"].startswith("monitoring.coreos.com/"):
        _validate_operator_resource(document)
    else:
        kubernetes_validate.validate(document, KUBERNETES_VERSION, strict=True)


def test_servicemonitor_check_rejects_a_bad_interval() -> None:
    monitor = _yaml(MONITORING / "servicemonitor.yaml")
    monitor["spec"]["endpoints"][0]["interval"] = "every now and then"
    with pytest.raises(ValueError, match="interval"):
        _validate_operator_resource(monitor)


def test_kustomizations_list_exactly_the_files_beside_them() -> None:
    for kustomization in K8S.rglob("kustomization.yaml"):
        spec = _yaml(kustomization)
        listed = set(spec.get("resources", [])) | {p["path"] for p in spec.get("patches", [])}
        present = {p.name for p in kustomization.parent.glob("*.yaml")} - {"kustomization.yaml"}
        assert listed == present, f"{kustomization.relative_to(REPO_ROOT)}: {listed ^ present}"


def _objects() -> dict[str, dict[str, Any]]:
    """The base's objects and the monitoring component's, by kind."""
    paths = [*K8S.glob("*.yaml"), *MONITORING.glob("*.yaml")]
    return {
        doc["kind"]: doc
        for p in paths
        if p.name != "kustomization.yaml"
        for doc in yaml.safe_load_all(p.read_text())
    }


def _container(deployment: dict[str, Any]) -> dict[str, Any]:
    containers = deployment["spec"]["template"]["spec"]["containers"]
    assert len(containers) == 1, "one process per pod: a single container"
    container: dict[str, Any] = containers[0]
    return container


def test_selectors_and_references_line_up() -> None:
    objs = _objects()
    deployment, service = objs["Deployment"], objs["Service"]
    pod_labels = deployment["spec"]["template"]["metadata"]["labels"]
    selector = deployment["spec"]["selector"]["matchLabels"]
    assert selector.items() <= pod_labels.items()
    assert service["spec"]["selector"].items() <= pod_labels.items()
    assert objs["PodDisruptionBudget"]["spec"]["selector"]["matchLabels"] == selector
    target = objs["HorizontalPodAutoscaler"]["spec"]["scaleTargetRef"]
    assert (target["kind"], target["name"]) == ("Deployment", deployment["metadata"]["name"])
    monitor = objs["ServiceMonitor"]["spec"]
    assert monitor["selector"]["matchLabels"].items() <= service["metadata"]["labels"].items()
    service_ports = {p["name"] for p in service["spec"]["ports"]}
    assert {e["port"] for e in monitor["endpoints"]} <= service_ports
    container_ports = {p["name"]: p["containerPort"] for p in _container(deployment)["ports"]}
    assert {p["targetPort"] for p in service["spec"]["ports"]} <= container_ports.keys()


def test_deployment_probes_ports_and_user_match_the_image() -> None:
    container = _container(_objects()["Deployment"])
    image_cmd = final_stage().one("CMD").exec_form()
    assert container["ports"][0]["containerPort"] == int(flag_value(image_cmd, "--port"))
    assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert container["livenessProbe"]["httpGet"]["path"] == "/healthz"
    named_ports = {p["name"] for p in container["ports"]}
    for probe in ("startupProbe", "livenessProbe", "readinessProbe"):
        assert container[probe]["httpGet"]["port"] in named_ports
    image_args = inherited(final_stage(), "ARG")
    image_uid = next(a.value for a in image_args if a.value.startswith("CHORUS_UID="))
    pod_security = _objects()["Deployment"]["spec"]["template"]["spec"]["securityContext"]
    assert pod_security["runAsUser"] == int(image_uid.split("=")[1])


def test_deployment_is_hardened_and_bounded() -> None:
    container = _container(_objects()["Deployment"])
    pod_security = _objects()["Deployment"]["spec"]["template"]["spec"]["securityContext"]
    assert pod_security["runAsNonRoot"] is True and pod_security["runAsUser"] > 0
    security = container["securityContext"]
    assert security["readOnlyRootFilesystem"] is True
    assert security["allowPrivilegeEscalation"] is False
    assert security["capabilities"]["drop"] == ["ALL"]
    for kind in ("requests", "limits"):
        assert {"cpu", "memory"} <= container["resources"][kind].keys()


def test_keys_come_from_a_secret() -> None:
    env = {e["name"]: e for e in _container(_objects()["Deployment"])["env"]}
    for name in ("CHORUS_API_KEYS", "CHORUS_ADMIN_KEYS"):
        assert "secretKeyRef" in env[name]["valueFrom"], f"{name} must not be a literal"
        # Without the Secret the pod still starts (open inference, reloads refused).
        assert env[name]["valueFrom"]["secretKeyRef"]["optional"] is True


def test_pods_drain_before_they_stop_and_bound_slow_clients() -> None:
    container = _container(_objects()["Deployment"])
    assert container["lifecycle"]["preStop"]["exec"]["command"][0] == "python"
    grace_s = _objects()["Deployment"]["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
    assert grace_s > 5, "the preStop sleep must leave time for uvicorn's own drain"


# --- kustomize's own rendering ------------------------------------------------------------------

KUBECTL = shutil.which("kubectl")
kustomize = pytest.mark.skipif(KUBECTL is None, reason="kubectl (with kustomize) not installed")


def _kustomize(directory: Path) -> list[dict[str, Any]]:
    result = subprocess.run(
        [str(KUBECTL), "kustomize", str(directory)], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    return [doc for doc in yaml.safe_load_all(result.stdout) if doc]


def _overlay(tmp_path: Path, components: list[str]) -> Path:
    """An overlay in ``tmp_path``: the base plus ``components``, by relative path."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    base = Path(os.path.relpath(K8S, tmp_path))
    spec = {
        "apiVersion": "kustomize.config.k8s.io/v1beta1",
        "kind": "Kustomization",
        "resources": [str(base)],
        "components": [str(base / "components" / c) for c in components],
    }
    (tmp_path / "kustomization.yaml").write_text(yaml.safe_dump(spec))
    return tmp_path


@kustomize
def test_the_base_renders_with_no_custom_resources_and_an_overridable_image() -> None:
    documents = _kustomize(K8S)
    for document in documents:
        assert not document["apiVersion"].startswith("monitoring.coreos.com/"), document["kind"]
        kubernetes_validate.validate(document, KUBERNETES_VERSION, strict=True)
    (deployment,) = [d for d in documents if d["kind"] == "Deployment"]
    # The name stays `chorus` (only the tag is set) so that an overlay's `images` still finds it.
    assert _container(deployment)["image"] == "chorus:0.1.0"
    assert {d["metadata"].get("namespace") for d in documents if d["kind"] != "Namespace"} == {
        "chorus"
    }


def test_the_hpa_alone_sets_the_deployments_scale() -> None:
    objs = _objects()
    target = objs["HorizontalPodAutoscaler"]["spec"]["scaleTargetRef"]
    assert target["name"] == objs["Deployment"]["metadata"]["name"]
    # A `replicas` beside an HPA resets its scale on every `kubectl apply`.
    assert "replicas" not in objs["Deployment"]["spec"]


CLUSTER_SCOPED_KINDS = frozenset({"Namespace"})
"""The only cluster-scoped kind the base and its components render."""


def readme_overlay() -> tuple[str, dict[str, Any]]:
    """The overlay deploy/README.md shows: its path (relative to the repository) and its spec."""
    text = (DEPLOY / "README.md").read_text()
    match = re.search(r"```yaml\n# (\S+/kustomization\.yaml)\n(.*?)```", text, re.DOTALL)
    assert match, "deploy/README.md has no ```yaml overlay block"
    return match.group(1), yaml.safe_load(match.group(2))


def _in_a_copy_of_the_repo(tmp_path: Path, overlays: dict[str, dict[str, Any]]) -> Path:
    """``deploy/k8s`` copied under ``tmp_path`` with ``overlays`` (path → spec) beside it."""
    shutil.copytree(K8S, tmp_path / "deploy" / "k8s")
    for path, spec in overlays.items():
        (tmp_path / path).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / path).write_text(yaml.safe_dump(spec))
    return tmp_path


def _assert_one_namespace(documents: list[dict[str, Any]], expected: str) -> None:
    (deployment,) = [d for d in documents if d["kind"] == "Deployment"]
    assert deployment["metadata"]["namespace"] == expected
    for document in documents:
        if document["kind"] not in CLUSTER_SCOPED_KINDS:
            where = f"{document['kind']}/{document['metadata']['name']}"
            assert document["metadata"].get("namespace") == expected, where


@kustomize
def test_the_readme_overlay_puts_everything_in_one_namespace_with_its_image(
    tmp_path: Path,
) -> None:
    path, spec = readme_overlay()
    assert "namespace" not in spec, "the README's overlay relies on the base's namespace"
    documents = _kustomize((_in_a_copy_of_the_repo(tmp_path, {path: spec}) / path).parent)
    for document in documents:
        _validate(document)
    _assert_one_namespace(documents, "chorus")
    kinds = {d["kind"] for d in documents}
    assert {"PersistentVolumeClaim", "ServiceMonitor", "PrometheusRule", "ConfigMap"} <= kinds
    (override,) = spec["images"]
    (deployment,) = [d for d in documents if d["kind"] == "Deployment"]
    assert override["name"] == "chorus"
    assert _container(deployment)["image"] == f"{override['newName']}:{override['newTag']}"
    (claim,) = [d for d in documents if d["kind"] == "PersistentVolumeClaim"]
    volumes = deployment["spec"]["template"]["spec"]["volumes"]
    claims = {
        v["persistentVolumeClaim"]["claimName"] for v in volumes if "persistentVolumeClaim" in v
    }
    assert claims == {claim["metadata"]["name"]}


@kustomize
@pytest.mark.parametrize("layout", ["own-namespace", "nested-with-prefix"])
def test_component_objects_follow_the_deployments_namespace(tmp_path: Path, layout: str) -> None:
    path, spec = readme_overlay()
    parent = Path(path).parent
    components = {"components": spec["components"]}
    if layout == "own-namespace":
        overlays = {path: {**spec, "namespace": "staging", "namePrefix": "s-"}}
        expected = "staging"
    else:  # the namespace and a prefix come from an overlay below the one with the components
        inner = str(parent.parent / "inner" / "kustomization.yaml")
        inner_spec = {"resources": spec["resources"], "namespace": "prod", "namePrefix": "p-"}
        overlays = {inner: inner_spec, path: {"resources": ["../inner"], **components}}
        expected = "prod"
    documents = _kustomize(_in_a_copy_of_the_repo(tmp_path, overlays) / parent)
    _assert_one_namespace(documents, expected)
    kinds = {d["kind"] for d in documents}
    assert {"PersistentVolumeClaim", "ServiceMonitor", "PrometheusRule", "ConfigMap"} <= kinds


@kustomize
def test_an_overlays_image_reaches_the_pod_spec(tmp_path: Path) -> None:
    # What `kustomize edit set image chorus=registry.example/team/chorus:1.2.3` writes.
    image = {"name": "chorus", "newName": "registry.example/team/chorus", "newTag": "1.2.3"}
    overlay = _overlay(tmp_path / "overlay", [])
    spec = _yaml(overlay / "kustomization.yaml")
    (overlay / "kustomization.yaml").write_text(yaml.safe_dump({**spec, "images": [image]}))
    (deployment,) = [d for d in _kustomize(overlay) if d["kind"] == "Deployment"]
    assert _container(deployment)["image"] == "registry.example/team/chorus:1.2.3"


@kustomize
def test_the_optional_components_render_valid_objects(tmp_path: Path) -> None:
    documents = _kustomize(_overlay(tmp_path, ["monitoring", "models-volume"]))
    for document in documents:
        _validate(document)
    kinds = {d["kind"]: d for d in documents}
    assert {
        "ServiceMonitor",
        "PrometheusRule",
        "ConfigMap",
        "PersistentVolumeClaim",
    } <= kinds.keys()
    dashboard = kinds["ConfigMap"]
    assert dashboard["metadata"]["labels"]["grafana_dashboard"] == "1"
    assert dashboard["data"]["chorus.json"] == DASHBOARD.read_text()
    for kind in ("ServiceMonitor", "PrometheusRule"):
        assert kinds[kind]["metadata"]["labels"]["release"] == "kube-prometheus-stack"
    assert kinds["PrometheusRule"]["spec"]["groups"] == rule_groups()


def test_the_monitoring_components_copies_agree_with_their_sources() -> None:
    generate = _load_generator()
    rule = _yaml(MONITORING / "prometheusrule.yaml")
    assert rule == generate.prometheus_rule(), "run deploy/k8s/components/monitoring/generate.py"
    copy = (MONITORING / "chorus-dashboard.json").read_bytes()
    assert copy == DASHBOARD.read_bytes(), "run deploy/k8s/components/monitoring/generate.py"


def _load_generator() -> Any:
    spec = importlib.util.spec_from_file_location("generate", MONITORING / "generate.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def strategic_merge(base: Any, patch: Any) -> Any:
    """The part of kustomize's strategic-merge patch that deployment-patch.yaml relies on.

    Maps merge key by key; lists of objects that all carry `name` (containers, env, volumes,
    volumeMounts) merge element-wise by name; anything else is replaced.
    """
    if isinstance(base, dict) and isinstance(patch, dict):
        return {
            **base,
            **{k: strategic_merge(base[k], v) if k in base else v for k, v in patch.items()},
        }
    named = isinstance(base, list) and isinstance(patch, list)
    if named and all(isinstance(x, dict) and "name" in x for x in [*base, *patch]):
        merged = {x["name"]: x for x in base}
        for item in patch:
            old = merged.get(item["name"])
            merged[item["name"]] = item if old is None else strategic_merge(old, item)
        return list(merged.values())
    return patch


def test_models_volume_component_yields_a_valid_deployment_reading_the_volume() -> None:
    component = K8S / "components" / "models-volume"
    patched = strategic_merge(_objects()["Deployment"], _yaml(component / "deployment-patch.yaml"))
    kubernetes_validate.validate(patched, KUBERNETES_VERSION, strict=True)
    container = _container(patched)
    env = {e["name"]: e.get("value") for e in container["env"]}
    mounts = {m["name"]: m for m in container["volumeMounts"]}
    assert env["CHORUS_MODEL_DIR"] == mounts["models"]["mountPath"]
    assert mounts["models"]["readOnly"] is True
    assert "CHORUS_API_KEYS" in env and "tmp" in mounts, "the patch must add, not replace"
    volumes = {v["name"]: v for v in patched["spec"]["template"]["spec"]["volumes"]}
    claim = volumes["models"]["persistentVolumeClaim"]["claimName"]
    assert claim == _yaml(component / "pvc.yaml")["metadata"]["name"]


def test_every_chorus_variable_deployed_is_a_setting() -> None:
    from service.settings import Settings

    prefix = Settings.model_config.get("env_prefix", "")
    known = {f"{prefix}{name}".upper() for name in Settings.model_fields}
    patch = _yaml(K8S / "components" / "models-volume" / "deployment-patch.yaml")
    deployed = [e["name"] for e in _container(_objects()["Deployment"])["env"]]
    deployed += [e["name"] for e in _container(patch)["env"]]
    compose = _yaml(DEPLOY / "compose.yaml")["services"]["chorus"]["environment"]
    deployed += [entry.split("=")[0] for entry in compose]
    unknown = {n for n in deployed if n.startswith("CHORUS_")} - known
    assert not unknown, f"not Settings fields: {sorted(unknown)}"


# --- Prometheus ---------------------------------------------------------------------------------

promtool = pytest.mark.skipif(
    shutil.which("promtool") is None,
    reason="promtool not installed (Debian package `prometheus`; run .ci/install-system-deps.sh)",
)


def _promtool(*args: str) -> None:
    result = subprocess.run(
        ["promtool", *args], cwd=PROMETHEUS, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stdout + result.stderr


@promtool
def test_promtool_checks_config() -> None:
    _promtool("check", "config", "prometheus.yml")


@promtool
def test_promtool_checks_rules() -> None:
    _promtool("check", "rules", "alerts.yml")


@promtool
def test_alert_rules_fire_on_their_unit_test_series() -> None:
    _promtool("test", "rules", "alerts_test.yml")


def test_alerts_cover_error_rate_latency_and_diversity_drift() -> None:
    alerts = {r["alert"]: r for g in rule_groups() for r in g["rules"] if "alert" in r}
    required = {"ChorusHighErrorRate", "ChorusHighP99Latency", "ChorusActionDiversityDrift"}
    assert required <= alerts.keys()
    for alert in alerts.values():
        assert alert["labels"]["severity"] in {"warning", "critical"}
        assert alert["annotations"]["summary"]


def test_compose_scrape_target_is_the_chorus_service_and_port() -> None:
    jobs = {j["job_name"]: j for j in _yaml(PROMETHEUS / "prometheus.yml")["scrape_configs"]}
    (target,) = jobs["chorus"]["static_configs"][0]["targets"]
    host, port = target.split(":")
    assert host in _yaml(DEPLOY / "compose.yaml")["services"]
    assert port == flag_value(final_stage().one("CMD").exec_form(), "--port")


def test_optional_drive_job_scrapes_the_drive_services_metrics_port() -> None:
    jobs = {j["job_name"]: j for j in _yaml(PROMETHEUS / "prometheus.yml")["scrape_configs"]}
    (target,) = jobs["chorus-drive"]["static_configs"][0]["targets"]
    drive = _yaml(DEPLOY / "compose.yaml")["services"]["drive"]
    # drive listens on loopback only, so it must share Prometheus's network namespace.
    assert drive["network_mode"] == "service:prometheus"
    assert target == f"localhost:{flag_value(drive['command'], '--metrics-port')}"


def test_compose_drive_command_is_accepted_by_the_chorus_cli() -> None:
    from chorus.cli import build_parser

    command = _yaml(DEPLOY / "compose.yaml")["services"]["drive"]["command"]
    assert command[0] == "chorus"
    args = build_parser().parse_args(command[1:])
    assert (args.command, args.metrics_port) == ("drive", 9100)


# --- Grafana and compose ------------------------------------------------------------------------


def _dashboard_variables() -> dict[str, dict[str, Any]]:
    dashboard = json.loads(DASHBOARD.read_text())
    return {v["name"]: v for v in dashboard["templating"]["list"]}


def test_dashboard_panels_use_the_datasource_variable() -> None:
    dashboard = json.loads(DASHBOARD.read_text())
    datasources = _yaml(GRAFANA / "provisioning" / "datasources" / "prometheus.yml")["datasources"]
    variables = _dashboard_variables()
    # A picker over every datasource of the provisioned type, so the dashboard imports into any
    # Grafana (kube-prometheus-stack's uid is not compose's) without editing uids.
    assert variables["datasource"]["type"] == "datasource"
    assert variables["datasource"]["query"] in {d["type"] for d in datasources}
    ids = [p["id"] for p in dashboard["panels"]]
    assert len(ids) == len(set(ids)), "panel ids must be unique"
    picked = {"type": "prometheus", "uid": "${datasource}"}
    for panel in dashboard["panels"]:
        if "datasource" in panel:
            assert panel["datasource"] == picked, panel["title"]
        for target in panel.get("targets", []):
            assert target["datasource"] == picked, panel["title"]
    for variable in variables.values():
        if variable["type"] == "query":
            assert variable["datasource"] == picked, variable["name"]


def test_dashboard_series_are_filtered_by_namespace_and_job() -> None:
    dashboard = json.loads(DASHBOARD.read_text())
    assert {"namespace", "job", "model"} <= _dashboard_variables().keys()
    for panel in dashboard["panels"]:
        for target in panel.get("targets", []):
            for metric, matchers in _PROMQL_SELECTOR.findall(target["expr"]):
                found = {(label, value) for label, _, value in _PROMQL_MATCHER.findall(matchers)}
                assert ("namespace", "$namespace") in found, (panel["title"], metric)
                # The controller's metrics come from the `chorus drive` job, not the server's.
                if not metric.startswith("chorus_controller_"):
                    assert ("job", "$job") in found, (panel["title"], metric)


def test_every_alert_links_a_runbook_section() -> None:
    headings = {
        re.sub(r"[^a-z0-9 -]", "", line.lstrip("#").strip().lower()).replace(" ", "-")
        for line in (DEPLOY / "README.md").read_text().splitlines()
        if line.startswith("#")
    }
    alerts = [rule for group in rule_groups() for rule in group["rules"] if "alert" in rule]
    assert alerts
    for rule in alerts:
        url = rule["annotations"]["runbook_url"]
        page, anchor = url.split("#")
        assert page == "deploy/README.md" and anchor == rule["alert"].lower(), url
        assert anchor in headings, f"deploy/README.md has no section for {rule['alert']}"


def test_dashboard_shows_traffic_latency_diversity_fallbacks_and_reloads() -> None:
    queried = set().union(*(promql_metric_names(e) for e in dashboard_expressions()))
    for metric in (
        "chorus_requests_total",
        "chorus_request_duration_seconds_bucket",
        "chorus_action_std_sum",
        "chorus_sigma_cv_sum",
        "chorus_controller_fallbacks_total",
        "chorus_reloads_total",
    ):
        assert metric in queried, f"no panel queries {metric}"


def test_compose_mounts_what_grafana_and_prometheus_are_provisioned_with() -> None:
    services = _yaml(DEPLOY / "compose.yaml")["services"]
    provider = _yaml(GRAFANA / "provisioning" / "dashboards" / "chorus.yml")["providers"][0]
    mounts = dict(v.split(":")[:2] for v in services["grafana"]["volumes"])
    assert mounts["./grafana/dashboards"] == provider["options"]["path"]
    assert mounts["./grafana/provisioning"] == "/etc/grafana/provisioning"
    prometheus_mounts = dict(v.split(":")[:2] for v in services["prometheus"]["volumes"])
    config = next(a for a in services["prometheus"]["command"] if a.startswith("--config.file="))
    assert config.split("=")[1] == f"{prometheus_mounts['./prometheus']}/prometheus.yml"
    for source in [*mounts, *prometheus_mounts]:
        assert not source.startswith(".") or (DEPLOY / source).is_dir(), source
    assert (DEPLOY / services["chorus"]["build"]["context"] / "Dockerfile").is_file()


def test_compose_builds_the_serving_image_and_the_drive_target_apart() -> None:
    services = _yaml(DEPLOY / "compose.yaml")["services"]
    chorus, drive = services["chorus"], services["drive"]
    # No target: the Dockerfile's last stage, the serving image without the simulator data.
    assert "target" not in chorus["build"] and final_stage().name != DRIVE_TARGET
    assert drive["build"] == {**chorus["build"], "target": DRIVE_TARGET}
    assert dockerfile_stage(DRIVE_TARGET).one("CMD").exec_form()[:2] == drive["command"][:2]
    # One tag per image, or building one would overwrite the other's.
    assert drive["image"].split(":")[0] != chorus["image"].split(":")[0]
    assert drive["image"].split(":")[1] == chorus["image"].split(":")[1]


# --- metric names against a real server ---------------------------------------------------------

ADMIN_KEY = "deploy-test-admin-key"

Exported = dict[str, list[dict[str, str]]]
"""Sample name (histogram suffixes included) → the label sets it was exported with."""


def _exported(metrics_text: str) -> Exported:
    samples: Exported = {}
    for family in text_string_to_metric_families(metrics_text):
        for sample in family.samples:
            samples.setdefault(sample.name, []).append(dict(sample.labels))
    return samples


@pytest.fixture(scope="module")
def exported_metrics(tmp_path_factory: pytest.TempPathFactory) -> Exported:
    """What a real server exports after real traffic and reloads (one accepted, one refused),
    plus what the `chorus drive` metrics exporter serves."""
    from clients import metrics as client_metrics
    from service.settings import Settings

    repo = tmp_path_factory.mktemp("deploy-models")
    bundle = build_test_bundle(repo, "default", members=3)
    settings = Settings(model_dir=repo, admin_keys=(SecretStr(ADMIN_KEY),))
    admin = {"Authorization": f"Bearer {ADMIN_KEY}"}
    with running_server(settings) as url, httpx.Client(base_url=url, timeout=10) as http:
        for _ in range(3):
            assert http.post("/v1/models/default/act", json={"observation": [0.1] * 28}).is_success
        batch = {"observations": [[0.0] * 28, [0.5] * 28]}
        assert http.post("/v1/models/default/act/batch", json=batch).is_success
        assert http.post("/v1/models/default/act", json={"observation": [1.0]}).status_code == 422
        assert http.post("/v1/models/default/reload", headers=admin).is_success
        (bundle / "ensemble.onnx").write_bytes(b"not an onnx graph")
        assert http.post("/v1/models/default/reload", headers=admin).is_client_error
        server_text = http.get("/metrics").text
    # What `chorus drive --metrics-port` serves: importing the controller declares every source
    # and fallback reason it can count (so each series shows, at zero, before the first hour).
    import clients.controller  # noqa: F401

    port = free_port()
    with client_metrics.serving_metrics(port):
        client_text = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=10).text
    return _exported(server_text + "\n" + client_text)


def _all_expressions() -> list[str]:
    return dashboard_expressions() + rule_expressions()


def test_every_queried_metric_is_exported(exported_metrics: Exported) -> None:
    queried = set().union(*(promql_metric_names(e) for e in _all_expressions()))
    missing = queried - exported_metrics.keys() - recorded_names() - PROMETHEUS_SYNTHETIC_METRICS
    assert not missing, f"queried but not exported: {sorted(missing)}"


def test_every_label_matched_or_grouped_on_is_exported(exported_metrics: Exported) -> None:
    for expr in _all_expressions():
        for metric, label, operator, value in promql_label_matchers(expr):
            if metric not in exported_metrics or label in PROMETHEUS_TARGET_LABELS:
                continue  # recorded or synthetic series (checked above), or a target label
            values = {labels.get(label) for labels in exported_metrics[metric]}
            assert values != {None}, f"{metric} has no label {label!r}"
            if operator == "=":
                assert value in values, f"{metric}{{{label}={value!r}}} never exported: {values}"
        names = promql_metric_names(expr)
        if names & recorded_names():
            continue  # a recorded series carries only the labels its rule kept
        available = {k for n in names for labels in exported_metrics.get(n, []) for k in labels}
        available |= PROMETHEUS_TARGET_LABELS
        missing = promql_grouping_labels(expr) - available
        assert not missing, f"{expr!r} groups by labels no selected metric has: {missing}"

"""What every test module shares: the fixtures of a real server over a model repository
(`tests.service_fixtures`) and of scripted hostile servers (`tests.client_fixtures`), and the
`slow` / `integration` markers (declared in pyproject.toml), given here in one place."""

from __future__ import annotations

import pytest

pytest_plugins = ["tests.service_fixtures", "tests.client_fixtures"]

INTEGRATION_MODULES = frozenset(
    {
        "test_api_v1",
        "test_api_v2",
        "test_auth",
        "test_bridge_mqtt",
        "test_cli",
        "test_cli_consistency",
        "test_client",
        "test_client_server",
        "test_controller",
        "test_controller_misbehaving",
        "test_controller_served_diversity",
        "test_deploy_manifests",
        "test_dockerfile",
        "test_drive",
        "test_e2e",
        "test_errors",
        "test_fleet",
        "test_guard",
        "test_heterogeneous",
        "test_hostile_params",
        "test_http_edges",
        "test_metrics",
        "test_multiworker_metrics",
        "test_oip_conformance",
        "test_openapi",
        "test_planner",
        "test_price_planner_serving",
        "test_prometheus_live",
        "test_protocol_ray",
        "test_readiness",
        "test_reload",
        "test_serve_cli",
        "test_serve_config",
        "test_served_diversity",
        "test_slow_clients",
    }
)
"""Modules whose tests start real uvicorn servers, brokers, Prometheus or subprocesses."""

SLOW_MODULES = frozenset({"test_dockerfile", "test_prometheus_live", "test_protocol_ray"})
"""Modules whose every test is slow (an image build replayed in a venv, a live Prometheus, Ray)."""

SLOW_TESTS = frozenset(
    {
        "test_guard::test_chorus_drive_discharge_guard_equals_in_process",
        "test_guard::test_the_sdp_blend_drives_as_in_process",
        "test_guard::test_pooled_bundle_drives_as_in_process",
        "test_bridge_mqtt::test_a_week_over_mqtt_equals_the_http_drive_through_a_broker_restart",
        "test_simulate_cli::test_sdp_is_fitted_on_the_fit_buildings",
        "test_e2e::test_ten_buildings_concurrently_equal_their_solo_runs",
        "test_fleet::test_kill_9_mid_hour_then_restart_answers_every_hour_once",
        "test_fleet::test_a_late_subscriber_never_gets_last_hours_setpoint_and_removal_clears_it",
    }
)
"""``module::test`` of the tests that take several seconds each (`--durations` in CI's log)."""


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        module = item.nodeid.split("::", 1)[0].rsplit("/", 1)[-1].removesuffix(".py")
        test = item.nodeid.split("::", 1)[-1].split("[", 1)[0]
        if module in INTEGRATION_MODULES:
            item.add_marker(pytest.mark.integration)
        if module in SLOW_MODULES or f"{module}::{test}" in SLOW_TESTS:
            item.add_marker(pytest.mark.slow)

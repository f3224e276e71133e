#!/usr/bin/env bash
# Install the system packages the test suite needs and pip cannot provide: Debian's `prometheus`
# package, which ships both `prometheus` (tests/service/test_prometheus_live.py) and `promtool`
# (tests/deploy/test_deploy_manifests.py), and Debian's `mosquitto` MQTT broker (tests/clients/home/test_bridge_mqtt.py).
# Idempotent: a machine that already has all three exits at once.
set -euo pipefail

# Debian installs the broker to /usr/sbin, which is not on every user's PATH.
has_mosquitto() { command -v mosquitto >/dev/null 2>&1 || [ -x /usr/sbin/mosquitto ]; }
if command -v prometheus >/dev/null 2>&1 && command -v promtool >/dev/null 2>&1 && has_mosquitto; then
  echo "install-system-deps: prometheus, promtool and mosquitto already installed"
  exit 0
fi

if ! command -v apt-get >/dev/null 2>&1; then
  echo "install-system-deps: no apt-get here; install Prometheus (prometheus, promtool) by hand" >&2
  exit 1
fi
if [ "$(id -u)" -eq 0 ]; then
  SUDO=()
elif command -v sudo >/dev/null 2>&1; then
  SUDO=(sudo)
else
  echo "install-system-deps: not root and no sudo; cannot apt-get install prometheus" >&2
  exit 1
fi
export DEBIAN_FRONTEND=noninteractive
"${SUDO[@]}" apt-get update
# --no-install-recommends keeps out the node exporter and friends; the tests need only the binaries.
"${SUDO[@]}" apt-get install -y --no-install-recommends prometheus mosquitto
# The package enables a system service; the tests start their own Prometheus on a free port, so a
# daemon that did start would only hold port 9090 and disk. Stop it if there is an init to ask.
# The same holds for mosquitto's daemon on port 1883: the bridge tests start their own broker.
for service in prometheus mosquitto; do
  if command -v systemctl >/dev/null 2>&1 && systemctl is-active --quiet "$service" 2>/dev/null; then
    "${SUDO[@]}" systemctl stop "$service" || true
  fi
done
echo "install-system-deps: installed $(prometheus --version 2>&1 | head -n 1)"

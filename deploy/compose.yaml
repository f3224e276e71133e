# One machine, whole stack:   docker compose -f deploy/compose.yaml up --build
#   Chorus      http://127.0.0.1:8000   (/docs for the OpenAPI page)
#   Prometheus  http://127.0.0.1:9090   (scrapes Chorus; rules from prometheus/alerts.yml)
#   Grafana     http://127.0.0.1:3000   (dashboard "Chorus", provisioned; anonymous read-only)
# Published ports bind to loopback only; put a reverse proxy in front to expose them.
name: chorus

services:
  chorus:
    build:
      context: ..
      dockerfile: Dockerfile
    image: chorus:0.1.0
    # Any CHORUS_* variable configures the server (see README.md). Listed without a value, a
    # variable is passed through from your shell when set there and left unset otherwise.
    environment:
      - CHORUS_API_KEYS
      - CHORUS_ADMIN_KEYS
      - CHORUS_DEFAULT_STRATEGY
      - CHORUS_LOG_LEVEL
    ports:
      - "127.0.0.1:8000:8000"
    # The same hardening as deploy/k8s/deployment.yaml: read-only root, scratch space in /tmp only.
    read_only: true
    tmpfs:
      - /tmp
    cap_drop:
      - ALL
    security_opt:
      - no-new-privileges:true
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v2.53.2
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
    volumes:
      - ./prometheus:/etc/prometheus:ro
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      chorus:
        condition: service_healthy
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.2.2
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/chorus.json
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:3000:3000"
    depends_on:
      - prometheus
    restart: unless-stopped

  # Optional (`docker compose --profile drive up`): drive the simulated batteries of the test
  # fold against the server, over and over (restart), exporting the controller's fallback and
  # decision counters for the dashboard. `chorus drive --metrics-port` listens on loopback only,
  # so the container joins Prometheus's network namespace, where the `chorus-drive` scrape job
  # reads localhost:9100; `chorus` still resolves through the shared namespace's DNS.
  # Its image is the Dockerfile's `drive` target: the serving image leaves the simulator data out.
  drive:
    profiles: ["drive"]
    build:
      context: ..
      dockerfile: Dockerfile
      target: drive
    image: chorus-drive:0.1.0
    network_mode: "service:prometheus"
    command:
      - chorus
      - drive
      - --url
      - http://chorus:8000
      - --buildings
      - 6-10
      - --split
      - test
      - --metrics-port
      - "9100"
      - --no-progress
    environment:
      - CHORUS_API_KEY
    read_only: true
    tmpfs:
      - /tmp
    depends_on:
      chorus:
        condition: service_healthy
      prometheus:
        condition: service_started
    restart: unless-stopped

volumes:
  prometheus-data:
  grafana-data:

# syntax=docker/dockerfile:1
# Chorus inference server: the `serve` extra only (no torch), the embedded bundles inside,
# one `chorus serve` process per container, configured through CHORUS_* environment variables.
#
#   docker build -t chorus:0.1.0 .                              # the serving image (default target)
#   docker run --rm -p 127.0.0.1:8000:8000 -e CHORUS_API_KEYS=secret chorus:0.1.0
#   docker build --target drive -t chorus-drive:0.1.0 .         # `chorus drive`: + simulator data
#
# tests/deploy/test_dockerfile.py replays the build stage below in a fresh venv (same COPY set, same RUN
# lines), so RUN lines refer to the virtual environment only through "$VIRTUAL_ENV".

# A tag, not a digest: no digest of this tag could be verified from here (no registry and no
# Docker daemon reachable; digests quoted by other projects are no evidence). To pin the base,
# put the digest `docker buildx imagetools inspect python:3.11-slim-bookworm` prints after the tag
# (python:3.11-slim-bookworm@sha256:…), here or with --build-arg PYTHON_IMAGE=….
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# --- build: resolve and install the serving dependencies into a self-contained venv -------------
FROM ${PYTHON_IMAGE} AS build
ENV VIRTUAL_ENV=/opt/chorus \
    SIM_DATA=/opt/sim-data \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
ENV PATH="$VIRTUAL_ENV/bin:$PATH"
WORKDIR /src
RUN python -m venv "$VIRTUAL_ENV"
# The dependencies first, exactly as locked (deploy/lock.py writes the `serve` extra's closure):
# this layer is rebuilt only when the lock changes, not on every source edit, and every build
# installs the same versions instead of whatever was newest that day.
COPY deploy/serve.lock.txt deploy/
RUN pip install --no-cache-dir -r deploy/serve.lock.txt
# Only what the wheels are built from: the import packages (their package data includes the
# embedded bundles under service/models/), the metadata and build files of the two distributions
# (chorus-ensembles here, chorus-ensembles-client in packaging/client/); never research/.
COPY pyproject.toml setup.py README.md ./
COPY packaging/ packaging/
COPY bundles/ bundles/
COPY service/ service/
COPY clients/ clients/
COPY trainer/ trainer/
COPY chorus/ chorus/
# A regular (non-editable) install of the project's two distributions alone (the client one, which
# the main one requires at its version, then the main one; their dependencies are in place), so
# the runtime stage needs nothing from /src; `pip check` fails the build when the lock no longer
# satisfies the project; then fail it if torch slipped in: the serving image must never carry
# the training stack. DL3013 wants pinned versions: this is the local project, nothing resolved.
# hadolint ignore=DL3013
RUN pip install --no-cache-dir --no-deps ./packaging/client . \
    && pip check \
    && python -c "import importlib.util, sys; sys.exit(importlib.util.find_spec('torch') is not None)"
# The simulator's CityLearn data (clients/sim/data/, package data of clients.sim) serves only
# `chorus drive` and `chorus simulate`, never `chorus serve`: move it out of the venv to $SIM_DATA,
# so the serving image does not carry it and the drive target copies it back. Installed, not
# excluded from the wheel, so `pip install .` outside Docker keeps it. The drive stage's COPY names
# the site-packages path, so the build fails here if PYTHON_IMAGE's Python minor version changes;
# then the installed packages must still import without the data (clients.sim loads it lazily).
# `python -I`: the installed packages, not the sources in the working directory /src.
RUN data="$(python -I -c 'import clients.sim, pathlib; print(pathlib.Path(clients.sim.__file__).parent / "data")')" \
    && expected="$VIRTUAL_ENV/lib/python3.11/site-packages/clients/sim/data" \
    && { [ "$data" = "$expected" ] || { echo "clients.sim data is at $data, not $expected" >&2; exit 1; }; } \
    && mv "$data" "$SIM_DATA" \
    && python -I -c "import clients.sim, chorus.cli, service.app"

# --- base: the interpreter and an unprivileged user; no compilers, no sources -------------------
FROM ${PYTHON_IMAGE} AS base
ARG CHORUS_UID=10001
# OCI image annotations (both targets inherit them). The version is pyproject.toml's (a test
# checks); pass the commit with --build-arg REVISION="$(git rev-parse HEAD)".
ARG CHORUS_VERSION=0.1.0
ARG REVISION=""
ARG PYTHON_IMAGE
LABEL org.opencontainers.image.title="chorus" \
      org.opencontainers.image.description="Serve diverse, uncertainty-weighted ensembles of RL home-battery controllers over HTTP." \
      org.opencontainers.image.version="${CHORUS_VERSION}" \
      org.opencontainers.image.revision="${REVISION}" \
      org.opencontainers.image.licenses="MIT" \
      org.opencontainers.image.base.name="${PYTHON_IMAGE}"
RUN groupadd --system --gid "${CHORUS_UID}" chorus \
    && useradd --system --uid "${CHORUS_UID}" --gid chorus --no-create-home \
       --home-dir /nonexistent --shell /usr/sbin/nologin chorus
# Bytecode was compiled at install time; never write .pyc at run time (read-only root filesystem).
ENV VIRTUAL_ENV=/opt/chorus \
    PATH="/opt/chorus/bin:$PATH" \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1
USER ${CHORUS_UID}:${CHORUS_UID}

# --- drive (`--target drive`): the same venv plus the simulator data, for `chorus drive` -------
# Not a server: no port, no HEALTHCHECK (a drive that fails exits, and its restart policy acts).
# The venv layer is the serving image's own, so a host holding both stores it once.
FROM base AS drive
COPY --from=build /opt/chorus /opt/chorus
COPY --from=build /opt/sim-data /opt/chorus/lib/python3.11/site-packages/clients/sim/data
# Against $CHORUS_URL (with $CHORUS_API_KEY), or append flags: `docker run IMAGE chorus drive --url …`.
CMD ["chorus", "drive", "--no-progress"]

# --- runtime (the default target): the serving image, the venv without the simulator data -----
FROM base AS runtime
COPY --from=build /opt/chorus /opt/chorus
EXPOSE 8000
# slim has no curl: probe liveness with the interpreter that is already there.
HEALTHCHECK --interval=15s --timeout=3s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2)"]
# 0.0.0.0 inside the container: the port is published (or fronted by a Service) from outside.
CMD ["chorus", "serve", "--host", "0.0.0.0", "--port", "8000"]

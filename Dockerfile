# syntax=docker/dockerfile:1
# Chorus inference server: the `serve` extra only (no torch), the embedded default bundle inside,
# one `chorus serve` process per container, configured through CHORUS_* environment variables.
#
#   docker build -t chorus:0.1.0 .
#   docker run --rm -p 127.0.0.1:8000:8000 -e CHORUS_API_KEYS=secret chorus:0.1.0
#
# tests/test_dockerfile.py replays the build stage below in a fresh venv (same COPY set, same RUN
# lines), so RUN lines refer to the virtual environment only through "$VIRTUAL_ENV".

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# --- build: resolve and install the serving dependencies into a self-contained venv -------------
FROM ${PYTHON_IMAGE} AS build
ENV VIRTUAL_ENV=/opt/chorus \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
ENV PATH="$VIRTUAL_ENV/bin:$PATH"
WORKDIR /src
RUN python -m venv "$VIRTUAL_ENV"
# Only what the wheel is built from: the three import packages (their package data includes the
# embedded bundle under service/models/default/) and the metadata files pyproject.toml names.
COPY pyproject.toml README.md ./
COPY service/ service/
COPY exporter/ exporter/
COPY clients/ clients/
# A regular (non-editable) install, so the runtime stage needs nothing from /src; then fail the
# build if torch slipped in, because the serving image must never carry the training stack.
# DL3013 wants pinned versions: this installs the local project, whose pyproject bounds them.
# hadolint ignore=DL3013
RUN pip install --no-cache-dir '.[serve]' \
    && python -c "import importlib.util, sys; sys.exit(importlib.util.find_spec('torch') is not None)"

# --- runtime: the interpreter, the venv, an unprivileged user; no compilers, no sources ---------
FROM ${PYTHON_IMAGE} AS runtime
ARG CHORUS_UID=10001
RUN groupadd --system --gid "${CHORUS_UID}" chorus \
    && useradd --system --uid "${CHORUS_UID}" --gid chorus --no-create-home \
       --home-dir /nonexistent --shell /usr/sbin/nologin chorus
COPY --from=build /opt/chorus /opt/chorus
# Bytecode was compiled at install time; never write .pyc at run time (read-only root filesystem).
ENV VIRTUAL_ENV=/opt/chorus \
    PATH="/opt/chorus/bin:$PATH" \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1
USER ${CHORUS_UID}:${CHORUS_UID}
EXPOSE 8000
# slim has no curl: probe liveness with the interpreter that is already there.
HEALTHCHECK --interval=15s --timeout=3s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2)"]
# 0.0.0.0 inside the container: the port is published (or fronted by a Service) from outside.
CMD ["chorus", "serve", "--host", "0.0.0.0", "--port", "8000"]

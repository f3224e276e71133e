"""The Dockerfile: linted by hadolint, its shape checked, and its build stage replayed for real.

No Docker engine runs here, so the build stage's own COPY and RUN lines are parsed out of the
Dockerfile and executed on this machine in a fresh directory tree that stands in for the image's
root: the same files copied, the same `python -m venv` and `pip install '.[serve]'` command lines
run. The install that results must hold no torch, and the image's own CMD (with only host and port
swapped for loopback and a free port) and HEALTHCHECK must serve and pass against it.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

from tests.service_fixtures import build_test_bundle, free_port, stop_process

REPO_ROOT = Path(__file__).resolve().parents[1]
DOCKERFILE = REPO_ROOT / "Dockerfile"
DOCKERIGNORE = REPO_ROOT / ".dockerignore"
HADOLINT = Path(sys.executable).with_name("hadolint")

PIP_INSTALL_TIMEOUT_S = 900
"""A cold `pip install '.[serve]'` resolves and unpacks onnxruntime, numpy, uvicorn… on 2 loaded
cores; minutes, not seconds."""
SERVER_START_TIMEOUT_S = 60.0
_ENV_REFERENCE = re.compile(r"\$(?:\{(\w+)\}|(\w+))")


@dataclass(frozen=True)
class Instruction:
    """One Dockerfile instruction: upper-case keyword, its argument text, its first line number."""

    keyword: str
    value: str
    line: int

    def exec_form(self) -> list[str]:
        """The JSON-array (exec form) argument, e.g. of CMD; raises if it is in shell form."""
        argv = json.loads(self.value)
        assert isinstance(argv, list) and all(isinstance(a, str) for a in argv), self
        return argv


@dataclass
class Stage:
    """A build stage: its FROM line, its name (`AS name`) and the instructions after it."""

    base: str
    name: str
    instructions: list[Instruction] = field(default_factory=list)

    def all(self, keyword: str) -> list[Instruction]:
        return [i for i in self.instructions if i.keyword == keyword]

    def one(self, keyword: str) -> Instruction:
        found = self.all(keyword)
        assert len(found) == 1, f"stage {self.name}: expected one {keyword}, found {len(found)}"
        return found[0]


def parse_dockerfile(text: str) -> list[Instruction]:
    """Split a Dockerfile into instructions, joining `\\` continuations and dropping comments.

    Docker drops comment lines even inside a continued instruction, and so does this.
    """
    instructions: list[Instruction] = []
    pending: list[str] = []
    start = 0
    for number, raw in enumerate(text.splitlines(), start=1):
        stripped = raw.strip()
        if not stripped or stripped.startswith("#"):
            continue
        if not pending:
            start = number
        continued = stripped.endswith("\\")
        pending.append(stripped[:-1].strip() if continued else stripped)
        if not continued:
            keyword, _, value = " ".join(pending).partition(" ")
            instructions.append(Instruction(keyword.upper(), value.strip(), start))
            pending = []
    assert not pending, "Dockerfile ends inside a continued instruction"
    return instructions


def split_stages(instructions: list[Instruction]) -> tuple[dict[str, str], list[Stage]]:
    """Global ARG defaults (before the first FROM) and the stages in order."""
    global_args: dict[str, str] = {}
    stages: list[Stage] = []
    for ins in instructions:
        if ins.keyword == "FROM":
            base, _, name = ins.value.partition(" AS ")
            stages.append(Stage(base=base.strip(), name=name.strip()))
        elif not stages:
            assert ins.keyword == "ARG", f"line {ins.line}: only ARG may precede FROM"
            key, _, default = ins.value.partition("=")
            global_args[key] = default
        else:
            stages[-1].instructions.append(ins)
    return global_args, stages


def expand(value: str, env: dict[str, str]) -> str:
    """Docker's `$VAR` / `${VAR}` substitution (unset expands to empty)."""
    return _ENV_REFERENCE.sub(lambda m: env.get(m.group(1) or m.group(2), ""), value)


def _dockerfile() -> tuple[dict[str, str], list[Stage]]:
    return split_stages(parse_dockerfile(DOCKERFILE.read_text()))


def _stage(name: str) -> Stage:
    _, stages = _dockerfile()
    return next(s for s in stages if s.name == name)


def final_stage() -> Stage:
    return _dockerfile()[1][-1]


def flag_value(argv: list[str], flag: str) -> str:
    return argv[argv.index(flag) + 1]


def _healthcheck_argv() -> list[str]:
    healthcheck = final_stage().one("HEALTHCHECK").value
    _, _, command = healthcheck.partition("CMD ")
    return json.loads(command)


def _dockerignore_excludes() -> list[str]:
    """The `**/` exclusion patterns of .dockerignore, which apply inside copied directories."""
    lines = [line.strip() for line in DOCKERIGNORE.read_text().splitlines()]
    return [line.removeprefix("**/") for line in lines if line.startswith("**/")]


# --- static checks ------------------------------------------------------------------------------


def test_hadolint_passes() -> None:
    result = subprocess.run(
        [str(HADOLINT), "--no-color", str(DOCKERFILE)], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stdout + result.stderr


def test_multi_stage_slim_python_311_base() -> None:
    global_args, stages = _dockerfile()
    assert len(stages) >= 2, "build and runtime must be separate stages"
    for stage in stages:
        base = expand(stage.base, global_args)
        assert re.fullmatch(r"python:3\.11-slim(-\w+)?", base), f"stage {stage.name}: {base}"
    runtime = final_stage()
    copies = [c.value for c in runtime.all("COPY")]
    assert all(c.startswith("--from=") for c in copies), "the runtime stage copies only artefacts"
    assert all("pip" not in r.value for r in runtime.all("RUN")), "installs belong to the build"


def test_runtime_runs_as_non_root_user() -> None:
    runtime = final_stage()
    user = expand(runtime.one("USER").value, _arg_defaults(runtime))
    uid = user.split(":")[0]
    assert uid.isdigit() and int(uid) > 0, f"USER must be a numeric non-root uid, got {user!r}"


def _arg_defaults(stage: Stage) -> dict[str, str]:
    return dict(a.value.split("=", 1) for a in stage.all("ARG") if "=" in a.value)


def test_cmd_is_exec_form_chorus_serve_on_all_interfaces() -> None:
    runtime = final_stage()
    argv = runtime.one("CMD").exec_form()
    assert argv[:2] == ["chorus", "serve"]
    assert flag_value(argv, "--host") == "0.0.0.0"
    assert not runtime.all("ENTRYPOINT"), "one process: CMD runs chorus directly"
    port = flag_value(argv, "--port")
    assert runtime.one("EXPOSE").value == port


def test_cmd_is_accepted_by_the_chorus_cli() -> None:
    from exporter.cli import build_parser

    argv = final_stage().one("CMD").exec_form()
    args = build_parser().parse_args(argv[1:])
    assert (args.command, args.host, args.port, args.model_dir) == ("serve", "0.0.0.0", 8000, None)


def test_healthcheck_probes_healthz_with_python_on_the_served_port() -> None:
    argv = _healthcheck_argv()
    assert argv[0] == "python", "slim images have no curl"
    port = flag_value(final_stage().one("CMD").exec_form(), "--port")
    assert f"127.0.0.1:{port}/healthz" in argv[-1]


def test_every_copy_source_is_allowed_by_dockerignore() -> None:
    allowed = {
        line.strip()[1:].rstrip("/")
        for line in DOCKERIGNORE.read_text().splitlines()
        if line.strip().startswith("!")
    }
    assert "*" in DOCKERIGNORE.read_text().splitlines(), ".dockerignore must be an allow-list"
    for copy in _stage("build").all("COPY"):
        *sources, _ = shlex.split(copy.value)
        for source in sources:
            assert source.rstrip("/") in allowed, f"COPY {source} is excluded by .dockerignore"
            assert (REPO_ROOT / source).exists(), f"COPY source {source} missing from the checkout"


def test_runtime_copies_the_build_venv_onto_its_path() -> None:
    build_env = expand(_stage("build").all("ENV")[0].value, {})
    venv = dict(pair.split("=", 1) for pair in shlex.split(build_env))["VIRTUAL_ENV"]
    runtime = final_stage()
    assert runtime.one("COPY").value == f"--from=build {venv} {venv}"
    env_text = " ".join(e.value for e in runtime.all("ENV"))
    assert f"{venv}/bin" in env_text, "the venv's bin/ must lead PATH so `chorus` resolves"


# --- the build stage, replayed ------------------------------------------------------------------


@dataclass(frozen=True)
class ReplayedImage:
    """Where the replayed build stage put things, as paths on this machine."""

    root: Path
    env: dict[str, str]

    @property
    def venv(self) -> Path:
        return Path(self.env["VIRTUAL_ENV"])

    def run(self, argv: list[str], *, timeout_s: float = 60) -> subprocess.CompletedProcess[str]:
        """Run `argv` with the image's environment (its PATH leads with the venv's bin/)."""
        return subprocess.run(argv, env=self.env, capture_output=True, text=True, timeout=timeout_s)


def replay_build_stage(stage: Stage, root: Path) -> dict[str, str]:
    """Execute `stage`'s ENV, WORKDIR, COPY and RUN lines with `root` standing in for `/`.

    Absolute paths in ENV values and WORKDIR are re-rooted under `root`; PATH starts from a
    directory holding only the base interpreter as `python` (what the slim image provides), so
    nothing resolves to the development venv. PIP_* settings of this machine (its package index)
    pass through: they play the part of the image build's network access.

    Returns:
        The environment after the stage, with paths re-rooted.
    """
    base_bin = root / "usr-local-bin"
    base_bin.mkdir(parents=True)
    (base_bin / "python").symlink_to(getattr(sys, "_base_executable", sys.executable))
    env = {k: v for k, v in os.environ.items() if k.startswith("PIP_") or k in ("HOME", "LANG")}
    env["PATH"] = f"{base_bin}:/usr/bin:/bin"
    workdir = root
    for ins in stage.instructions:
        if ins.keyword == "ENV":
            for pair in shlex.split(ins.value):
                key, _, value = pair.partition("=")
                value = expand(value, env)
                env[key] = _reroot(value, root)
        elif ins.keyword == "WORKDIR":
            workdir = Path(_reroot(ins.value, root))
            workdir.mkdir(parents=True, exist_ok=True)
        elif ins.keyword == "COPY":
            *sources, dest = shlex.split(ins.value)
            for source in sources:
                _copy_into(REPO_ROOT / source, workdir / dest, trailing_slash=source.endswith("/"))
        elif ins.keyword == "RUN":
            result = subprocess.run(
                ["/bin/sh", "-c", ins.value],
                cwd=workdir,
                env=env,
                capture_output=True,
                text=True,
                timeout=PIP_INSTALL_TIMEOUT_S,
            )
            assert result.returncode == 0, f"RUN (line {ins.line}) failed:\n{result.stderr[-4000:]}"
        else:
            raise AssertionError(f"line {ins.line}: replay does not know {ins.keyword}")
    return env


def _reroot(value: str, root: Path) -> str:
    """`/opt/x` → `<root>/opt/x`; anything else (relative, a PATH list) unchanged."""
    if value.startswith("/") and ":" not in value:
        return str(root / value.lstrip("/"))
    return value


def _copy_into(source: Path, dest: Path, *, trailing_slash: bool) -> None:
    ignore = shutil.ignore_patterns(*_dockerignore_excludes())
    if source.is_dir():
        # Docker copies a directory's contents; `COPY service/ service/` lands in ./service.
        target = dest if trailing_slash or dest.name == source.name else dest / source.name
        shutil.copytree(source, target, ignore=ignore, dirs_exist_ok=True)
    else:
        dest.mkdir(parents=True, exist_ok=True)
        shutil.copy2(source, dest / source.name)


@pytest.fixture(scope="session")
def replayed_image(tmp_path_factory: pytest.TempPathFactory) -> ReplayedImage:
    """The build stage run once per session (it is the slow part: a full pip install)."""
    root = tmp_path_factory.mktemp("image-root")
    env = replay_build_stage(_stage("build"), root)
    # The runtime stage's own environment on top (PYTHONDONTWRITEBYTECODE, …), paths re-rooted.
    for ins in final_stage().all("ENV"):
        for pair in shlex.split(ins.value):
            key, _, value = pair.partition("=")
            if key not in ("PATH", "VIRTUAL_ENV"):
                env[key] = _reroot(expand(value, env), root)
    return ReplayedImage(root=root, env=env)


@contextmanager
def serving(image: ReplayedImage, argv: list[str], extra_env: dict[str, str]) -> Iterator[str]:
    """Run `argv` (a `chorus serve …` command line) from the replayed install; yield its URL.

    The process is always terminated (then killed, if it lingers) on exit.
    """
    port = flag_value(argv, "--port")
    proc = subprocess.Popen(
        argv,
        env={**image.env, **extra_env},
        cwd=image.root,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        _wait_for_healthz(url, proc)
        yield url
    finally:
        stop_process(proc)


def _wait_for_healthz(url: str, proc: subprocess.Popen[str]) -> None:
    deadline = time.monotonic() + SERVER_START_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            output = proc.stdout.read() if proc.stdout else ""
            raise AssertionError(f"chorus serve exited with {proc.returncode}:\n{output[-4000:]}")
        try:
            if httpx.get(f"{url}/healthz", timeout=1.0).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise AssertionError(f"chorus serve did not answer {url}/healthz in {SERVER_START_TIMEOUT_S} s")


def _image_cmd_on_loopback(port: int) -> list[str]:
    """The image's CMD verbatim except `--host`/`--port`: tests listen on 127.0.0.1 only."""
    argv = final_stage().one("CMD").exec_form()
    argv[argv.index("--host") + 1] = "127.0.0.1"
    argv[argv.index("--port") + 1] = str(port)
    return argv


def _healthcheck_on(port: int) -> list[str]:
    image_port = flag_value(final_stage().one("CMD").exec_form(), "--port")
    argv = _healthcheck_argv()
    argv[-1] = argv[-1].replace(f"127.0.0.1:{image_port}/", f"127.0.0.1:{port}/")
    return argv


@pytest.mark.timeout(PIP_INSTALL_TIMEOUT_S + 120)
def test_serve_install_has_the_serving_stack_and_no_torch(
    replayed_image: ReplayedImage,
) -> None:
    listed = replayed_image.run(
        [str(replayed_image.venv / "bin" / "python"), "-m", "pip", "list", "--format=json"],
        timeout_s=120,
    )
    installed = {p["name"].lower().replace("_", "-") for p in json.loads(listed.stdout)}
    assert "torch" not in installed
    assert not any(name.startswith("nvidia-") for name in installed), sorted(installed)
    assert {
        "chorus-ensembles",
        "fastapi",
        "uvicorn",
        "onnxruntime",
        "prometheus-client",
    } <= installed
    assert "onnx" not in installed, "only the exporter writes ONNX graphs (train extra)"


EMBEDDED_DEFAULT = REPO_ROOT / "service" / "models" / "default" / "manifest.json"
needs_embedded_default = pytest.mark.skipif(
    not EMBEDDED_DEFAULT.is_file(),
    reason="no trained default bundle in this checkout (service/models/default/): nothing to "
    "package yet (`chorus export` writes it)",
)


@needs_embedded_default
@pytest.mark.timeout(PIP_INSTALL_TIMEOUT_S + 120)
def test_serve_install_embeds_the_default_bundle(replayed_image: ReplayedImage) -> None:
    probe = (
        "import importlib.resources as r; "
        "print(r.files('service').joinpath('models/default/manifest.json').is_file())"
    )
    result = replayed_image.run([str(replayed_image.venv / "bin" / "python"), "-c", probe])
    assert result.stdout.strip() == "True", result.stderr


@pytest.mark.timeout(PIP_INSTALL_TIMEOUT_S + 120)
def test_image_cmd_serves_a_repository_from_chorus_env(
    replayed_image: ReplayedImage, tmp_path: Path
) -> None:
    repo = tmp_path / "models"
    build_test_bundle(repo, "tiny", members=2, obs_dim=28, version="docker.1")
    port = free_port()
    with serving(replayed_image, _image_cmd_on_loopback(port), {"CHORUS_MODEL_DIR": str(repo)}):
        base = f"http://127.0.0.1:{port}"
        assert httpx.get(f"{base}/readyz", timeout=5).status_code == 200
        listed = httpx.get(f"{base}/v1/models", timeout=5).json()
        assert "tiny" in json.dumps(listed), listed
        answer = httpx.post(
            f"{base}/v1/models/tiny/act", json={"observation": [0.0] * 28}, timeout=5
        )
        assert answer.status_code == 200, answer.text
        assert answer.json()["model"] == {"name": "tiny", "version": "docker.1"}
        health = replayed_image.run(_healthcheck_on(port), timeout_s=30)
        assert health.returncode == 0, health.stderr
    # The same probe must fail once nothing listens, or the HEALTHCHECK could never report trouble.
    assert replayed_image.run(_healthcheck_on(port), timeout_s=30).returncode != 0


@needs_embedded_default
@pytest.mark.timeout(PIP_INSTALL_TIMEOUT_S + 120)
def test_image_cmd_serves_the_embedded_default_bundle(replayed_image: ReplayedImage) -> None:
    port = free_port()
    with serving(replayed_image, _image_cmd_on_loopback(port), {}):
        base = f"http://127.0.0.1:{port}"
        assert httpx.get(f"{base}/readyz", timeout=5).status_code == 200
        model = httpx.get(f"{base}/v1/models/default", timeout=5)
        assert model.status_code == 200, model.text

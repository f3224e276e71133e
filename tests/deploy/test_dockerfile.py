"""The Dockerfile: linted by hadolint, its shape checked, and its build stage replayed for real.

No Docker engine runs here, so the build stage's own COPY and RUN lines are parsed out of the
Dockerfile and executed on this machine in a fresh directory tree that stands in for the image's
root: the same files copied, the same `python -m venv` and `pip install '.[serve]'` command lines
run; then the target's own `COPY --from=build` lines. The serving image (the default, last target)
must hold no torch and no simulator data, and its own CMD (with only host and port swapped for
loopback and a free port) and HEALTHCHECK must serve its embedded bundles and pass against it. The
`drive` target must hold the data, and its `chorus drive` must drive the served bundles.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
import tomllib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest
from packaging.utils import canonicalize_name

from tests import REPO_ROOT
from tests.service_fixtures import build_test_bundle, free_port, stop_process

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


def dockerfile_stage(name: str) -> Stage:
    _, stages = _dockerfile()
    return next(s for s in stages if s.name == name)


def final_stage() -> Stage:
    """The serving image: `docker build .` builds the last stage."""
    return _dockerfile()[1][-1]


DRIVE_TARGET = "drive"


def stage_chain(target: Stage) -> list[Stage]:
    """`target` and the stages it is built FROM, base first (a FROM that names a stage)."""
    _, stages = _dockerfile()
    by_name = {s.name: s for s in stages}
    chain = [target]
    while chain[0].base in by_name:
        chain.insert(0, by_name[chain[0].base])
    return chain


def inherited(target: Stage, keyword: str) -> list[Instruction]:
    """Every `keyword` instruction that holds in `target`, its parents' first."""
    return [i for stage in stage_chain(target) for i in stage.all(keyword)]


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
    earlier: set[str] = set()
    for stage in stages:
        base = expand(stage.base, global_args)
        assert base in earlier or re.fullmatch(r"python:3\.11-slim(-\w+)?", base), stage.name
        earlier.add(stage.name)
    for target in (final_stage(), dockerfile_stage(DRIVE_TARGET)):
        for stage in stage_chain(target):
            copies = [c.value for c in stage.all("COPY")]
            assert all(c.startswith("--from=build ") for c in copies), f"{stage.name}: artefacts"
            assert all("pip" not in r.value for r in stage.all("RUN")), f"{stage.name}: no installs"


@pytest.mark.parametrize("target", ["runtime", DRIVE_TARGET])
def test_images_run_as_non_root_user(target: str) -> None:
    chain = stage_chain(dockerfile_stage(target))
    (user_line,) = inherited(chain[-1], "USER")
    defining = next(s for s in chain if user_line in s.instructions)
    user = expand(user_line.value, _arg_defaults(defining))
    uid = user.split(":")[0]
    assert uid.isdigit() and int(uid) > 0, f"USER must be a numeric non-root uid, got {user!r}"


def test_runtime_is_the_default_target() -> None:
    assert final_stage().name == "runtime"
    assert final_stage().one("CMD").exec_form()[:2] == ["chorus", "serve"]


def test_drive_target_runs_chorus_drive_and_claims_no_health_endpoint() -> None:
    from chorus.cli import build_parser

    drive = dockerfile_stage(DRIVE_TARGET)
    argv = drive.one("CMD").exec_form()
    assert build_parser().parse_args(argv[1:]).command == "drive"
    # `chorus drive` is no server: a HEALTHCHECK or EXPOSE would report a port nothing listens on.
    assert not inherited(drive, "HEALTHCHECK") and not inherited(drive, "EXPOSE")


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
    from chorus.cli import build_parser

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
    for copy in dockerfile_stage("build").all("COPY"):
        *sources, _ = shlex.split(copy.value)
        for source in sources:
            assert source.rstrip("/") in allowed, f"COPY {source} is excluded by .dockerignore"
            assert (REPO_ROOT / source).exists(), f"COPY source {source} missing from the checkout"


LOCK = REPO_ROOT / "deploy" / "serve.lock.txt"


def _locked() -> dict[str, str]:
    """deploy/serve.lock.txt as canonical name → version."""
    pins = [line for line in LOCK.read_text().splitlines() if line and not line.startswith("#")]
    return {canonicalize_name(n): v for n, v in (line.split("==") for line in pins)}


def test_dependencies_install_from_the_lock_in_a_layer_before_the_sources() -> None:
    build = dockerfile_stage("build")
    keywords = [(i.keyword, i.value) for i in build.instructions if i.keyword in ("COPY", "RUN")]
    lock_install = keywords.index(("RUN", "pip install --no-cache-dir -r deploy/serve.lock.txt"))
    # Only the lock is copied before it, so a source edit leaves that layer cached.
    assert [v for k, v in keywords[:lock_install] if k == "COPY"] == [
        "deploy/serve.lock.txt deploy/"
    ]
    project = next(v for k, v in keywords[lock_install + 1 :] if k == "RUN" and "pip install" in v)
    assert "--no-deps" in project and "pip check" in project, project


def test_the_lock_pins_every_serve_requirement_within_its_bounds() -> None:
    lock = _load_lock_module()
    locked = _locked()
    for requirement in lock.serve_requirements():
        name = canonicalize_name(requirement.name)
        assert name in locked, f"{name} is not locked: run deploy/lock.py"
        assert requirement.specifier.contains(locked[name]), (requirement, locked[name])
    assert LOCK.read_text().startswith(lock.HEADER)


def _load_lock_module() -> Any:
    spec = importlib.util.spec_from_file_location("deploy_lock", REPO_ROOT / "deploy" / "lock.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_images_carry_oci_labels_with_the_projects_version() -> None:
    base = dockerfile_stage("base")
    args = _arg_defaults(base)
    labels = dict(
        pair.split("=", 1) for line in base.all("LABEL") for pair in shlex.split(line.value)
    )
    project = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["project"]
    for key in ("title", "description", "version", "revision", "licenses", "base.name"):
        assert f"org.opencontainers.image.{key}" in labels, key
    assert expand(labels["org.opencontainers.image.version"], args) == project["version"]
    assert labels["org.opencontainers.image.licenses"] == project["license"]["text"]
    assert labels["org.opencontainers.image.description"] == project["description"]
    for target in ("runtime", DRIVE_TARGET):
        assert base in stage_chain(dockerfile_stage(target)), target


def _build_env() -> dict[str, str]:
    build_env = expand(dockerfile_stage("build").all("ENV")[0].value, {})
    return dict(pair.split("=", 1) for pair in shlex.split(build_env))


def test_runtime_copies_the_build_venv_onto_its_path() -> None:
    venv = _build_env()["VIRTUAL_ENV"]
    runtime = final_stage()
    assert runtime.one("COPY").value == f"--from=build {venv} {venv}"
    env_text = " ".join(e.value for e in inherited(runtime, "ENV"))
    assert f"{venv}/bin" in env_text, "the venv's bin/ must lead PATH so `chorus` resolves"


def test_drive_copies_the_same_venv_and_the_moved_data_back() -> None:
    venv, sim_data = _build_env()["VIRTUAL_ENV"], _build_env()["SIM_DATA"]
    copies = [c.value for c in dockerfile_stage(DRIVE_TARGET).all("COPY")]
    assert copies[0] == final_stage().one("COPY").value, "one venv layer, shared by both images"
    (data_copy,) = copies[1:]
    _, source, dest = shlex.split(data_copy)
    assert source == sim_data
    # The build stage's RUN checks the package sits here before it moves the data out.
    assert dest == f"{venv}/lib/python3.11/site-packages/clients/sim/data"
    expected = dest.replace(venv, "$VIRTUAL_ENV")
    assert any(f'expected="{expected}"' in r.value for r in dockerfile_stage("build").all("RUN"))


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
        """Run `argv` with the image's environment (its PATH leads with the venv's bin/).

        From the image's root, so `python -c` cannot import the checkout's sources from the cwd.
        """
        return subprocess.run(
            argv, env=self.env, cwd=self.root, capture_output=True, text=True, timeout=timeout_s
        )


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


def replay_image(target: Stage, root: Path) -> ReplayedImage:
    """The build stage replayed under `root`, then `target`'s chain of stages on top of it.

    The venv holds absolute paths (scripts' shebangs), so the target's filesystem is the build's
    own tree: a `COPY --from=build` onto the same path is already in place, any other copies
    the build's file or directory to its destination. Each target gets its own `root`.
    """
    env = replay_build_stage(dockerfile_stage("build"), root)
    for stage in stage_chain(target):
        for ins in stage.all("COPY"):
            origin, source, dest = shlex.split(ins.value)
            assert origin == "--from=build", f"line {ins.line}: only build artefacts are copied"
            if source != dest:
                built = Path(_reroot(source, root))
                assert built.exists(), f"line {ins.line}: the build stage left no {source}"
                shutil.copytree(built, _reroot(dest, root))
        # The stage's own environment on top (PYTHONDONTWRITEBYTECODE, …), paths re-rooted.
        for ins in stage.all("ENV"):
            for pair in shlex.split(ins.value):
                key, _, value = pair.partition("=")
                if key not in ("PATH", "VIRTUAL_ENV"):
                    env[key] = _reroot(expand(value, env), root)
    return ReplayedImage(root=root, env=env)


@pytest.fixture(scope="session")
def replayed_image(tmp_path_factory: pytest.TempPathFactory) -> ReplayedImage:
    """The serving image, replayed once per session (the slow part: a full pip install)."""
    return replay_image(final_stage(), tmp_path_factory.mktemp("image-root"))


@pytest.fixture(scope="session")
def replayed_drive_image(tmp_path_factory: pytest.TempPathFactory) -> ReplayedImage:
    """The `drive` target, replayed into a root of its own (a second pip install)."""
    return replay_image(dockerfile_stage(DRIVE_TARGET), tmp_path_factory.mktemp("drive-image-root"))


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
        "chorus-ensembles-client",
        "fastapi",
        "uvicorn",
        "onnxruntime",
        "prometheus-client",
    } <= installed
    assert "onnx" not in installed, "only the exporter writes ONNX graphs (train extra)"
    # Exactly the lock: every build the same versions (plus the project's two, pip and setuptools).
    versions = {
        canonicalize_name(p["name"]): p["version"]
        for p in json.loads(listed.stdout)
        if canonicalize_name(p["name"])
        not in ("chorus-ensembles", "chorus-ensembles-client", "pip", "setuptools")
    }
    assert versions == _locked()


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


EMBEDDED_BUNDLES = sorted(
    m.parent.name for m in EMBEDDED_DEFAULT.parents[1].glob("*/manifest.json")
)
"""Every bundle the checkout embeds (service/models/<name>/manifest.json): the image serves all."""


@needs_embedded_default
@pytest.mark.timeout(PIP_INSTALL_TIMEOUT_S + 120)
def test_image_cmd_serves_every_embedded_bundle(replayed_image: ReplayedImage) -> None:
    port = free_port()
    with serving(replayed_image, _image_cmd_on_loopback(port), {}):
        base = f"http://127.0.0.1:{port}"
        assert httpx.get(f"{base}/readyz", timeout=5).status_code == 200
        for name in EMBEDDED_BUNDLES:
            model = httpx.get(f"{base}/v1/models/{name}", timeout=5)
            assert model.status_code == 200, f"{name}: {model.text}"


_SIM_DATA_PROBE = (
    "import importlib.resources as r; print(r.files('clients.sim').joinpath('data').is_dir())"
)
_LOAD_BUILDING_PROBE = (
    "from clients.sim import citylearn_data as d; d.verify_checksums(); "
    "print(len(d.load_building(6).non_shiftable_load_kwh))"
)


@pytest.mark.timeout(PIP_INSTALL_TIMEOUT_S + 120)
def test_serving_image_leaves_the_simulator_data_out(replayed_image: ReplayedImage) -> None:
    python = str(replayed_image.venv / "bin" / "python")
    # The package still imports (the CLI imports it for `chorus simulate`); only its data is gone.
    absent = replayed_image.run([python, "-c", f"import clients.sim; {_SIM_DATA_PROBE}"])
    assert absent.stdout.strip() == "False", absent.stderr
    leftovers = list(replayed_image.venv.rglob("*.csv.gz"))
    assert not leftovers, leftovers[:3]
    loading = replayed_image.run([python, "-c", _LOAD_BUILDING_PROBE])
    assert loading.returncode != 0 and "DataError" in loading.stderr, loading.stderr[-2000:]


@pytest.mark.timeout(2 * PIP_INSTALL_TIMEOUT_S + 120)
def test_drive_image_holds_the_verified_simulator_data(
    replayed_drive_image: ReplayedImage,
) -> None:
    python = str(replayed_drive_image.venv / "bin" / "python")
    present = replayed_drive_image.run([python, "-c", _SIM_DATA_PROBE])
    assert present.stdout.strip() == "True", present.stderr
    loaded = replayed_drive_image.run([python, "-c", _LOAD_BUILDING_PROBE], timeout_s=120)
    assert loaded.returncode == 0, loaded.stderr[-2000:]
    assert loaded.stdout.strip() == "8760", "one year of hourly rows"


@needs_embedded_default
@pytest.mark.timeout(2 * PIP_INSTALL_TIMEOUT_S + 180)
def test_drive_image_cmd_drives_the_serving_images_default_bundle(
    replayed_image: ReplayedImage, replayed_drive_image: ReplayedImage
) -> None:
    """What compose's `drive` service does: the drive target's CMD against the serving image."""
    port = free_port()
    drive_argv = dockerfile_stage(DRIVE_TARGET).one("CMD").exec_form()
    drive_argv += ["--url", f"http://127.0.0.1:{port}", "--buildings", "6,7", "--hours", "24"]
    drive_argv += ["--json", "--fail-on-fallback"]
    with serving(replayed_image, _image_cmd_on_loopback(port), {}):
        drove = replayed_drive_image.run(drive_argv, timeout_s=120)
    assert drove.returncode == 0, drove.stderr[-2000:]
    rows = json.loads(drove.stdout)
    assert [(row["building"], row["fallbacks"]) for row in rows] == [(6, 0), (7, 0)], rows

"""The two distributions built from this tree (packaging/chorus_split.py), built and installed for
real: what each wheel holds, that the client one installs and talks to a server alone, that the
pair installs offline and side by side without sharing a file, and that the READMEs say so.

Offline: wheels come from `pip wheel --no-deps --no-build-isolation`, and a fresh venv gets its
third-party dependencies (httpx, numpy, setuptools for builds) as links to this environment's
installed distributions, never from an index.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import pytest
from packaging.requirements import Requirement

from tests import REPO_ROOT

CLIENT_DIR = REPO_ROOT / "packaging" / "client"
CLIENT = "chorus-ensembles-client"
MAIN = "chorus-ensembles"
TREE = ("pyproject.toml", "setup.py", "README.md", "packaging")
"""What the builds read besides the import packages (the Dockerfile copies the same)."""
PACKAGES = ("bundles", "service", "clients", "trainer", "chorus")
PIP_TIMEOUT_S = 240


def _load(name: str, path: Path) -> Any:
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


split = _load("chorus_split", REPO_ROOT / "packaging" / "chorus_split.py")
lock = _load("deploy_lock", REPO_ROOT / "deploy" / "lock.py")


def _project(pyproject: Path) -> dict[str, Any]:
    return tomllib.loads(pyproject.read_text())["project"]


# --- the split itself (no build) --------------------------------------------------------------


def test_client_modules_are_the_import_closure_of_the_public_names() -> None:
    """`CLIENT_MODULES` is exactly what `from clients import X` can import at run time, with
    the packages around it: nothing the client needs is left to the main distribution, nothing
    else is shipped twice."""
    import grimp

    import clients

    graph = grimp.build_graph("clients", "bundles", exclude_type_checking_imports=True)
    needed = set(clients._EXPORTS.values())
    for module in list(needed):
        needed |= graph.find_upstream_modules(module)
    needed = {m for m in needed if m.partition(".")[0] in ("clients", "bundles")}
    with_parents = {".".join(m.split(".")[:i]) for m in needed for i in range(1, m.count(".") + 2)}
    assert with_parents == split.CLIENT_MODULES


def test_the_two_distributions_have_one_version_and_the_main_requires_the_client() -> None:
    main, client = _project(REPO_ROOT / "pyproject.toml"), _project(CLIENT_DIR / "pyproject.toml")
    assert (main["name"], client["name"]) == (MAIN, CLIENT)
    assert client["version"] == main["version"]
    assert f"{CLIENT}=={main['version']}" in main["dependencies"]
    # The `client` extra (kept for existing install lines) means the client's dependencies.
    assert sorted(client["dependencies"]) == sorted(main["optional-dependencies"]["client"])


def test_make_installs_the_client_distribution_beside_the_project() -> None:
    """A fresh clone's `make serve` / `make test`: the main distribution requires the client one,
    which no index has, so each editable install names it first."""
    makefile = (REPO_ROOT / "Makefile").read_text()
    client_dir = re.search(r"^CLIENT := (\S+)$", makefile, re.MULTILINE)
    assert client_dir is not None and (REPO_ROOT / client_dir.group(1)) == CLIENT_DIR
    installs = [line.strip() for line in makefile.splitlines() if "pip install -q -e" in line]
    assert len(installs) == 2, installs
    for line in installs:
        assert re.search(r"-e \./\$\(CLIENT\) -e '\.\[(serve|dev)\]'$", line), line


def test_the_readme_names_the_packages_extras_and_the_client_install() -> None:
    """The install paragraph of README.md: every import package it names exists, every extra
    it names is in pyproject.toml, and it points at the client distribution."""
    readme = (REPO_ROOT / "README.md").read_text()
    paragraph = next(p for p in readme.split("\n\n") if p.startswith("The distribution"))
    named = set(re.findall(r"`(\w+)`", paragraph))
    assert set(PACKAGES) <= named, paragraph
    extras = set(_project(REPO_ROOT / "pyproject.toml")["optional-dependencies"])
    mentioned = set(re.findall(r"`\[(\w+)\]`", paragraph))
    assert mentioned and mentioned <= extras, (mentioned, extras)
    assert CLIENT in paragraph and "packaging/client" in paragraph, paragraph
    # From a checkout, pip must be given the client distribution's directory: no index has it.
    assert "pip install ./packaging/client '.[serve]'" in paragraph, paragraph
    assert "pip install ./packaging/client" in readme
    import chorus
    import clients

    assert chorus.__version__ == clients.__version__ != "0+unknown"


# --- wheels and fresh environments -----------------------------------------------------------


@dataclass(frozen=True)
class Venv:
    """A fresh venv without pip: the outer pip installs into it (`pip --python`)."""

    root: Path

    @property
    def python(self) -> Path:
        return self.root / "bin" / "python"

    def pip(self, *args: str) -> subprocess.CompletedProcess[str]:
        return _run(
            [sys.executable, "-m", "pip", "--python", str(self.python), "-q", *args],
            timeout_s=PIP_TIMEOUT_S,
        )

    def run(self, code: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
        # The venv's own interpreter, outside the checkout: no PYTHONPATH, no source directory.
        return subprocess.run(
            [str(self.python), "-c", code],
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
            cwd=self.root,
            env={"PATH": os.environ.get("PATH", ""), "OMP_NUM_THREADS": "1", **(env or {})},
        )


def _run(argv: list[str], *, timeout_s: float) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    done = subprocess.run(
        argv, capture_output=True, text=True, timeout=timeout_s, check=False, env=env
    )
    assert done.returncode == 0, f"{argv}: {done.stdout}{done.stderr}"
    return done


def _link_installed(requirements: list[str], into: Path) -> None:
    """Link the installed files (packages and their .dist-info) of ``requirements``' closure."""
    into.mkdir(parents=True, exist_ok=True)
    for name in lock.closure([Requirement(r) for r in requirements]):
        dist = metadata.distribution(name)
        for top in {Path(str(f)).parts[0] for f in dist.files or []}:
            source = Path(str(dist.locate_file(top)))
            if top in ("..", "bin", "__pycache__") or not source.exists():
                continue
            if not (into / top).exists():
                (into / top).symlink_to(source)


def _venv(root: Path, requirements: list[str]) -> Venv:
    _run([sys.executable, "-m", "venv", "--without-pip", str(root)], timeout_s=120)
    venv = Venv(root)
    site = venv.run("import sysconfig; print(sysconfig.get_paths()['purelib'])").stdout.strip()
    _link_installed(requirements, root / "deps")
    (Path(site) / "deps.pth").write_text(f"{root / 'deps'}\n")
    return venv


@pytest.fixture(scope="module")
def tree(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of what the builds read, so builds leave nothing in the checkout."""
    root = tmp_path_factory.mktemp("tree")
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "build", "*.egg-info")
    for name in (*TREE, *PACKAGES):
        source = REPO_ROOT / name
        if source.is_dir():
            shutil.copytree(source, root / name, ignore=ignore)
        else:
            shutil.copy2(source, root / name)
    return root


@pytest.fixture(scope="module")
def wheels(tree: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("wheels")
    _run(
        [
            *(sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation"),
            *("-w", str(out), str(tree / "packaging" / "client"), str(tree)),
        ],
        timeout_s=PIP_TIMEOUT_S,
    )
    found = {w.name.split("-")[0]: w for w in out.glob("*.whl")}
    return {MAIN: found["chorus_ensembles"], CLIENT: found["chorus_ensembles_client"]}


def _names(wheel: Path) -> set[str]:
    with zipfile.ZipFile(wheel) as archive:
        return {n for n in archive.namelist() if ".dist-info/" not in n}


def _module_file(module: str) -> str:
    is_package = (REPO_ROOT / module.replace(".", "/")).is_dir()
    path = module.replace(".", "/")
    return f"{path}/__init__.py" if is_package else f"{path}.py"


@pytest.mark.slow
@pytest.mark.timeout(PIP_TIMEOUT_S + 60)
def test_the_client_wheel_holds_the_client_alone(wheels: dict[str, Path]) -> None:
    client, main = _names(wheels[CLIENT]), _names(wheels[MAIN])
    assert client == {_module_file(m) for m in split.CLIENT_MODULES} | {"clients/py.typed"}
    for name in client:
        assert not name.startswith(("service/", "trainer/", "chorus/", "clients/home/")), name
        assert not name.startswith("clients/sim/data/") and not name.endswith(".onnx"), name
    assert not client & main, "a file in both distributions: pip would let one overwrite it"
    # Nothing lost in the split: every module of the tree is in one of the two.
    modules = {
        str(p.relative_to(REPO_ROOT))
        for package in PACKAGES
        for p in (REPO_ROOT / package).rglob("*.py")
        if "__pycache__" not in p.parts
    }
    assert modules <= client | main, sorted(modules - client - main)
    assert any(n.endswith(".onnx") for n in main) and any("sim/data/" in n for n in main)
    assert wheels[CLIENT].stat().st_size < 200_000 < wheels[MAIN].stat().st_size


CLIENT_ALONE = """
import dataclasses, importlib.util, json
import clients
from clients import AsyncChorusClient, BatteryController, ChorusClient
from clients.results import ActResult
absent = [m for m in ("service", "trainer", "chorus", "clients.home", "clients.drive", "fastapi",
                      "onnxruntime") if importlib.util.find_spec(m) is not None]
print(json.dumps({
    "version": clients.__version__,
    "file": clients.__file__,
    "present": absent,
    "act_result_fields": [f.name for f in dataclasses.fields(ActResult)],
}))
"""

SDP_BLEND = """
from clients import BatteryController, ChorusClient, ControllerConfig
from clients.sim.citylearn_data import DataError
try:
    config = ControllerConfig(rule_blend=0.5, blend_rule="sdp")
    BatteryController(ChorusClient("http://127.0.0.1:9"), config)
except DataError as error:
    print(error)
"""


@pytest.fixture(scope="module")
def client_venv(wheels: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Venv:
    dependencies = _project(CLIENT_DIR / "pyproject.toml")["dependencies"]
    venv = _venv(tmp_path_factory.mktemp("client") / "venv", dependencies)
    venv.pip("install", "--no-deps", "--no-index", str(wheels[CLIENT]))
    return venv


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.timeout(PIP_TIMEOUT_S * 2)
def test_the_client_installs_and_imports_alone(client_venv: Venv) -> None:
    import json

    done = client_venv.run(CLIENT_ALONE)
    assert done.returncode == 0, done.stderr
    found = json.loads(done.stdout)
    assert found["present"] == [], "a client install must not carry these"
    assert found["version"] == _project(CLIENT_DIR / "pyproject.toml")["version"]
    assert Path(found["file"]).is_relative_to(client_venv.root)
    assert "planner" in found["act_result_fields"]
    refused = client_venv.run("import service")
    assert refused.returncode == 1 and "No module named 'service'" in refused.stderr
    sdp = client_venv.run(SDP_BLEND)
    assert sdp.returncode == 0, sdp.stderr
    assert "missing from the data directory" in sdp.stdout, sdp.stdout


def _python_blocks(markdown: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", markdown, re.DOTALL)


@pytest.fixture
def default_server(tmp_path: Path) -> Iterator[str]:
    from service.settings import Settings
    from tests.service_fixtures import running_server

    shutil.copytree(REPO_ROOT / "service" / "models" / "default", tmp_path / "default")
    with running_server(Settings(model_dir=tmp_path)) as url:
        yield url


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.timeout(PIP_TIMEOUT_S * 2)
def test_the_client_readme_snippet_runs_against_a_server(
    client_venv: Venv, default_server: str
) -> None:
    [snippet] = _python_blocks((CLIENT_DIR / "README.md").read_text())
    done = client_venv.run(snippet, env={"CHORUS_URL": default_server})
    assert done.returncode == 0, done.stderr
    source, _, action = done.stdout.strip().partition(" ")
    assert source == "server", done.stdout
    assert re.fullmatch(r"\[-?[0-9.e+-]+\]", action), action


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.timeout(PIP_TIMEOUT_S * 3)
def test_the_pair_installs_from_a_checkout_side_by_side(tree: Path, tmp_path: Path) -> None:
    """`pip install ./packaging/client .` offline resolves the main distribution's requirement
    on the client one; removing the main one leaves the client working (no file was shared)."""
    main_dependencies = [
        d for d in _project(REPO_ROOT / "pyproject.toml")["dependencies"] if CLIENT not in d
    ]
    client_dependencies = _project(CLIENT_DIR / "pyproject.toml")["dependencies"]
    venv = _venv(tmp_path / "venv", [*main_dependencies, *client_dependencies, "setuptools"])
    venv.pip(
        "install", "--no-index", "--no-build-isolation", str(tree / "packaging/client"), str(tree)
    )
    venv.pip("check")
    both = venv.run(
        "import clients.client, clients.drive, clients.sim.citylearn_data as d, "
        "service.version; d.verify_checksums(); print(service.version.version())"
    )
    assert both.returncode == 0, both.stderr
    assert both.stdout.strip() == _project(REPO_ROOT / "pyproject.toml")["version"]
    venv.pip("uninstall", "-y", MAIN)
    alone = venv.run("from clients import BatteryController, ChorusClient\nimport clients.drive")
    assert "No module named 'clients.drive'" in alone.stderr, alone.stderr


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.timeout(PIP_TIMEOUT_S * 3)
def test_the_editable_pair_sees_every_module_of_the_checkout(tree: Path, tmp_path: Path) -> None:
    """What `make serve` / `make test` install: both distributions editable, one view of the
    sources, the client's modules and the rest from the same directories."""
    dependencies = [*_project(CLIENT_DIR / "pyproject.toml")["dependencies"], "setuptools"]
    venv = _venv(tmp_path / "venv", dependencies)
    venv.pip(
        "install",
        "--no-deps",
        "--no-index",
        "--no-build-isolation",
        "-e",
        str(tree / "packaging/client"),
        "-e",
        str(tree),
    )
    done = venv.run(
        "import clients.client, clients.drive, clients.home.profile, bundles.planning, "
        "bundles.numbers, service.version\n"
        "for m in (clients.client, clients.drive, clients.home.profile, bundles.planning, "
        "bundles.numbers, service.version): print(m.__file__)"
    )
    assert done.returncode == 0, done.stderr
    assert all(Path(line).is_relative_to(tree) for line in done.stdout.split()), done.stdout

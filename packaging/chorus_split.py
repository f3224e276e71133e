"""Which source modules go into which of the two distributions built from this tree.

`chorus-ensembles-client` (packaging/client/) is the HTTP client and the battery controller with
what they import and nothing else: no server, trainer, CLI, ONNX bundles or simulator data. The
main distribution, `chorus-ensembles` (the repository root), holds every other module and depends
on the client distribution at the same version, so no file is in both (pip would let one
distribution overwrite the other's files and uninstalling either would break the other).

Both builds are setuptools with `build_py` filtered by `CLIENT_MODULES`, the one list of the
split; tests/test_packaging.py checks it against the client modules' import closure.
Editable installs see whole directories (the client's puts the checkout itself on `sys.path`,
as `PYTHONPATH=$PWD` does), so a development checkout sees every module of both.
"""

from __future__ import annotations

from setuptools.command.build_py import build_py

# The import closure of `clients.client` and `clients.controller` (the controller's fallback and
# blend rules live in `clients.sim`, its planner in `bundles.planning`), package `__init__`s
# included. Numpy and httpx only; `clients.metrics` uses prometheus-client when it is there.
CLIENT_MODULES: frozenset[str] = frozenset(
    {
        "bundles",
        "bundles.planning",
        "clients",
        "clients.client",
        "clients.controller",
        "clients.errors",
        "clients.guard",
        "clients.metrics",
        "clients.results",
        "clients.retry",
        "clients.transport",
        "clients.wire",
        "clients.sim",
        "clients.sim.baselines",
        "clients.sim.battery",
        "clients.sim.blend",
        "clients.sim.citylearn_data",
        "clients.sim.costs",
        "clients.sim.rollout",
        "clients.sim.sdp",
        "clients.sim.splits",
        "clients.sim.vec_env",
    }
)

# The packages the client distribution's modules live in (each keeps only CLIENT_MODULES).
CLIENT_PACKAGES: tuple[str, ...] = ("bundles", "clients", "clients.sim")


def _dotted(package: str, module: str) -> str:
    return package if module == "__init__" else f"{package}.{module}"


class ClientBuildPy(build_py):
    """`build_py` for `chorus-ensembles-client`: only the modules in `CLIENT_MODULES`."""

    def find_package_modules(self, package: str, package_dir: str) -> list[tuple[str, str, str]]:
        found = super().find_package_modules(package, package_dir)
        return [m for m in found if _dotted(m[0], m[1]) in CLIENT_MODULES]


class MainBuildPy(build_py):
    """`build_py` for `chorus-ensembles`: every module but those of the client distribution."""

    def find_package_modules(self, package: str, package_dir: str) -> list[tuple[str, str, str]]:
        found = super().find_package_modules(package, package_dir)
        return [m for m in found if _dotted(m[0], m[1]) not in CLIENT_MODULES]

"""Packaging: ranges in pyproject.toml, the exact versions once in constraints.txt, shared by
scripts/install.sh, the Dockerfile and CI (scripts/test.sh runs install.sh)."""
import importlib.metadata as md
import re
import tomllib

from packaging.requirements import Requirement
from packaging.version import Version

from tests import REPO

PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]


def pins() -> dict[str, str]:
    out = {}
    for line in (REPO / "constraints.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, sep, version = line.partition("==")
            assert sep, f"constraints.txt: {line!r} is not an exact pin"
            assert version, f"constraints.txt: {line!r} is not an exact pin"
            out[name.lower().replace("_", "-")] = version
    return out


def requirements() -> list[Requirement]:
    reqs = [Requirement(r) for r in PYPROJECT["dependencies"]]
    for extra in PYPROJECT["optional-dependencies"].values():
        reqs += [Requirement(r) for r in extra if not r.startswith("admap[")]
    return reqs


def test_dependencies_are_ranges_pinned_once_in_constraints():
    pinned = pins()
    for req in requirements():
        specs = {s.operator for s in req.specifier}
        assert "==" not in specs, f"{req}: give a range (>= tested, < next break)"
        assert {">=", "<"} <= specs, f"{req}: give a range (>= tested, < next break)"
        key = req.name.lower().replace("_", "-")
        assert key in pinned, f"{req.name} has no pin in constraints.txt"
        assert req.specifier.contains(Version(pinned[key])), f"constraints.txt {key}=={pinned[key]} outside {req}"


def test_install_docker_and_ci_install_with_the_constraints():
    install = (REPO / "scripts" / "install.sh").read_text()
    assert install.count("-c constraints.txt") == 2
    assert "ADMAP_TORCH_INDEX" in install
    assert "bash scripts/install.sh" in (REPO / "scripts" / "test.sh").read_text()
    docker = (REPO / "Dockerfile").read_text()
    pip_runs = re.findall(r"RUN python -m pip install ([^\n]*)", docker)
    assert pip_runs
    assert all(r.startswith("-c constraints.txt") for r in pip_runs)
    assert "COPY constraints.txt" in docker
    assert "!constraints.txt" in (REPO / ".dockerignore").read_text()
    # no exact version anywhere else
    for text in (install, docker):
        assert not re.search(r"torch==\d", text)


def test_this_environment_is_the_constrained_one():
    """What install.sh checks before it installs anything: every pin (local labels aside) and a CPU torch."""
    import torch

    for name, version in pins().items():
        if name == "spconv":  # the lidar benchmark's optional column
            continue
        assert md.version(name).split("+")[0] == version, name
    assert torch.version.cuda is None

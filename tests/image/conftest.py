"""Fixtures for the container image tests: podman installed, the image built, a map and its index.

These tests are ``image`` (and ``slow``): not in ``make test``; ``make image-test`` runs them,
and so does CI (.ci/run), as root on a clean machine: they install podman themselves.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.image import podman_env

BIN = Path(sys.executable).parent


def pytest_configure(config):
    config.addinivalue_line("markers", "image: builds and runs the container image with podman "
                                       "(make image-test)")


def _cli(name: str, *args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    r = subprocess.run([str(BIN / name), *args], capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{name} {' '.join(args)} exited {r.returncode}:\n{r.stderr[-3000:]}"
    return r


@pytest.fixture(scope="session")
def podman_ready() -> None:
    """podman, runc and debootstrap, installed with apt-get where missing.

    Skips only where they cannot be installed at all; with RPR_IMAGE_TEST_REQUIRED=1 (CI) that
    fails instead, so CI never passes without building the image.
    """
    try:
        podman_env.ensure_installed()
    except podman_env.Unavailable as exc:
        if os.environ.get("RPR_IMAGE_TEST_REQUIRED") == "1":
            pytest.fail(f"RPR_IMAGE_TEST_REQUIRED=1 but podman cannot be installed: {exc}")
        pytest.skip(f"podman cannot be installed here: {exc}")


@pytest.fixture(scope="session")
def image(podman_ready, tmp_path_factory) -> dict:
    """The project's image, built with podman (layers cached between runs).

    The base is a debootstrapped Debian (no registry of base images is reachable here) unless
    RPR_IMAGE_BASE names another; RPR_IMAGE_DOCKERFILE builds another Dockerfile (to check that
    a broken one fails these tests).
    """
    base = os.environ.get("RPR_IMAGE_BASE") or podman_env.ensure_debian_base()
    wheel = podman_env.stage_torch_wheel()
    dockerfile = Path(os.environ.get("RPR_IMAGE_DOCKERFILE") or podman_env.REPO / "Dockerfile")
    log = tmp_path_factory.mktemp("image") / "build.log"
    info = podman_env.build(podman_env.IMAGE, base=base, dockerfile=dockerfile, log=log)
    return {**info, "tag": podman_env.IMAGE, "base": base, "torch_wheel": wheel}


@pytest.fixture(scope="session")
def town(tmp_path_factory) -> Path:
    """The small simulated town, made with the project's own CLI (the demo's map: seed 0)."""
    out = tmp_path_factory.mktemp("town") / "small"
    out.parent.chmod(0o755)
    _cli("rpr-data", "synth", "--size", "small", "--seed", "0", "--out", str(out))
    return out


@pytest.fixture(scope="session")
def host_indexes(town, tmp_path_factory) -> Path:
    """The folder *above* an index of the town built on the host (what the image mounts)."""
    indexes = tmp_path_factory.mktemp("indexes")
    indexes.chmod(0o755)  # pytest makes its folders 0700; the image's user is not root
    _cli("rpr-index", "build", str(town), "--out", str(indexes / "map"))
    return indexes

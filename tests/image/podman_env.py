"""podman on machines like CI's: install it, make a base image without a registry, build the image.

What works here (issue 17): Debian's podman, runc and debootstrap; ``docker/podman/containers.conf``
(runc with cgroupfs, no default ulimits: crun fails on these machines' cgroups and rlimits); a
base image debootstrapped from Debian's archive and imported, since no registry of base images
is reachable; torch's CPU wheel from this machine's own pip sources, bind-mounted into the build.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import ssl
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
CONTAINERS_CONF = REPO / "docker" / "podman" / "containers.conf"
WHEELS = REPO / "docker" / "wheels"
DEBIAN_BASE = "localhost/debian:bookworm"
IMAGE = "localhost/rpr:latest"  # the name docker/compose.yaml's services use (rpr:latest)
PACKAGES = ("podman", "runc", "debootstrap")
TORCH = "torch==2.13.0"


class Unavailable(Exception):
    """podman is not installed and cannot be installed on this machine."""


def env() -> dict[str, str]:
    """The environment every podman call here runs in."""
    return {**os.environ, "CONTAINERS_CONF": str(CONTAINERS_CONF)}


def ensure_installed() -> None:
    """Install Debian's podman, runc and debootstrap where one is missing (needs root and apt-get)."""
    missing = [p for p in PACKAGES if shutil.which(p) is None]
    if not missing:
        return
    if os.geteuid() != 0 or shutil.which("apt-get") is None:
        raise Unavailable(f"{', '.join(missing)} not installed, and installing them needs root and "
                          f"apt-get (uid {os.geteuid()}, apt-get {shutil.which('apt-get')})")
    apt_env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    for cmd in (["apt-get", "update", "-q"],
                ["apt-get", "install", "-y", "-q", "--no-install-recommends", *PACKAGES]):
        r = subprocess.run(cmd, env=apt_env, capture_output=True, text=True, timeout=900)
        if r.returncode != 0:
            raise Unavailable(f"`{' '.join(cmd)}` failed ({r.returncode}): {r.stderr.strip()[-1500:]}")
    still = [p for p in PACKAGES if shutil.which(p) is None]
    if still:
        raise Unavailable(f"apt-get installed the packages but {still} are still not on PATH")


def podman(*args: str, timeout: float = 120, check: bool = True,
           extra_env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """``podman ARGS`` with this project's containers.conf; raises with its output on failure."""
    r = subprocess.run(["podman", *args], env={**env(), **(extra_env or {})}, capture_output=True,
                       text=True, timeout=timeout)
    if check and r.returncode != 0:
        raise RuntimeError(f"podman {' '.join(args)} exited {r.returncode}:\n{r.stdout[-3000:]}\n"
                           f"{r.stderr[-3000:]}")
    return r


def image_exists(name: str) -> bool:
    return podman("image", "exists", name, check=False).returncode == 0


def ensure_debian_base(name: str = DEBIAN_BASE, suite: str = "bookworm") -> str:
    """A minimal Debian image from Debian's archive (debootstrap, then podman import); made once."""
    if image_exists(name):
        return name
    with tempfile.TemporaryDirectory(prefix="rpr-rootfs-") as tmp:
        rootfs = Path(tmp) / "rootfs"
        r = subprocess.run(["debootstrap", "--variant=minbase", suite, str(rootfs),
                            "http://deb.debian.org/debian"], capture_output=True, text=True,
                           timeout=1200)
        if r.returncode != 0:
            raise RuntimeError(f"debootstrap {suite} failed ({r.returncode}):\n{r.stdout[-2000:]}\n"
                               f"{r.stderr[-2000:]}")
        tar = subprocess.Popen(["tar", "-C", str(rootfs), "-c", "."], stdout=subprocess.PIPE)
        imp = subprocess.run(["podman", "import", "-", name], stdin=tar.stdout, env=env(),
                             capture_output=True, text=True, timeout=600)
        tar.stdout.close()
        if tar.wait() != 0 or imp.returncode != 0:
            raise RuntimeError(f"importing {rootfs} as {name} failed: {imp.stderr[-2000:]}")
    return name


def stage_torch_wheel() -> Path | None:
    """Put torch's CPU wheel from this machine's own pip sources in docker/wheels/, or None.

    ``--no-index``: only files pip's find-links already name (on these machines, /opt/wheels);
    nothing is downloaded. Without one the build takes torch from ``TORCH_INDEX_URL``.
    """
    present = sorted(WHEELS.glob("torch-2.13.0+cpu-*.whl"))
    if present:
        return present[0]
    r = subprocess.run([sys.executable, "-m", "pip", "download", TORCH, "--no-deps", "--no-index",
                        "-d", str(WHEELS), "-q"], capture_output=True, text=True, timeout=600)
    got = sorted(WHEELS.glob("torch-*.whl"))
    cpu = [w for w in got if "+cpu" in w.name]
    for w in got:  # a CUDA build here would make the image pull several GB of CUDA libraries
        if w not in cpu:
            w.unlink()
    if r.returncode != 0 or not cpu:
        return None
    return cpu[0]


def ca_bundle() -> str | None:
    """The CA bundle this machine's pip trusts, for builds behind a TLS-inspecting proxy."""
    for path in (os.environ.get("PIP_CERT"), os.environ.get("SSL_CERT_FILE"),
                 ssl.get_default_verify_paths().cafile, "/etc/ssl/certs/ca-certificates.crt"):
        if path and Path(path).is_file():
            return path
    return None


def build(tag: str = IMAGE, base: str = DEBIAN_BASE, dockerfile: Path | None = None,
          extras: str = "", log: Path | None = None, timeout: float = 2400) -> dict:
    """``podman build`` of the project's Dockerfile; returns {seconds, size_bytes, log}.

    ``--format docker``: the OCI format has no HEALTHCHECK, which the tests use.
    """
    dockerfile = dockerfile or REPO / "Dockerfile"
    args = ["build", "--format", "docker", "-f", str(dockerfile), "-t", tag,
            "--build-arg", f"BASE_IMAGE={base}", "--build-arg", f"RPR_EXTRAS={extras}"]
    ca = ca_bundle()
    if ca:
        args += ["--secret", f"id=ca-bundle,src={ca}"]
    t0 = time.monotonic()
    r = subprocess.run(["podman", *args, str(REPO)], env=env(), stdout=subprocess.PIPE,
                       stderr=subprocess.STDOUT, text=True, timeout=timeout)
    seconds = time.monotonic() - t0
    if log is not None:
        log.write_text(r.stdout)
    if r.returncode != 0:
        raise RuntimeError(f"podman build of {dockerfile} exited {r.returncode} after {seconds:.0f} s"
                           f"{f' (full log: {log})' if log else ''}; its last lines:\n{r.stdout[-4000:]}")
    # the images this tag replaced: on a machine that rebuilds often they fill the disk
    podman("image", "prune", "-f", check=False, timeout=300)
    return {"seconds": seconds, "size_bytes": image_size(tag), "log": str(log) if log else None}


def image_size(tag: str) -> int:
    return int(podman("image", "inspect", tag, "--format", "{{.Size}}").stdout.strip())


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def health(container: str) -> str:
    """The status podman records from the image's HEALTHCHECK (healthy, unhealthy, starting)."""
    r = podman("inspect", container, "--format", "{{json .State.Health}}")
    return (json.loads(r.stdout) or {}).get("Status", "")


def wait_healthy(container: str, timeout: float = 240, poll: float = 0.5) -> float:
    """Run the image's HEALTHCHECK until it passes; seconds waited.

    podman schedules health checks with systemd timers, which these machines lack, so the check
    is run here by ``podman healthcheck run``: the image's own command, its status recorded.
    """
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        state = podman("inspect", container, "--format", "{{.State.Status}}").stdout.strip()
        if state not in ("running", "created", "configured"):
            logs = podman("logs", container, check=False)
            raise RuntimeError(f"container {container} is {state} before it was healthy; its log:\n"
                               f"{(logs.stdout + logs.stderr)[-4000:]}")
        if podman("healthcheck", "run", container, check=False, timeout=30).returncode == 0:
            return time.monotonic() - t0
        time.sleep(poll)
    logs = podman("logs", container, check=False)
    raise RuntimeError(f"{container} not healthy after {timeout:.0f} s; its log:\n"
                       f"{(logs.stdout + logs.stderr)[-4000:]}")


def remove(*containers: str) -> None:
    for c in containers:
        podman("rm", "-f", "-t", "5", c, check=False, timeout=60)

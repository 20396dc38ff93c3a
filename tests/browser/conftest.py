"""Fixtures of the browser tests: the system's Chromium under Playwright, and a real rpr-serve.

The tests need Debian's ``chromium`` (``apt-get install chromium``) and the ``playwright``
package (the ``test`` extra); Playwright is pointed at that browser and never downloads one.
Without either, they skip and say which is missing.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

CHROMIUM_CANDIDATES = ("/usr/bin/chromium", "/usr/bin/chromium-browser")


def chromium_path() -> str | None:
    """The Chromium to drive: $RPR_CHROMIUM, else Debian's, else one on the PATH."""
    given = os.environ.get("RPR_CHROMIUM")
    if given:
        return given if Path(given).is_file() else None
    for path in CHROMIUM_CANDIDATES:
        if Path(path).is_file():
            return path
    return shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def browser():
    """A headless Chromium (the system's), shared by one module's tests.

    Module scope, not session: Playwright's sync API keeps an asyncio loop running on this
    thread while it is open, and every later test that calls ``asyncio.run`` would fail.
    """
    sync_api = pytest.importorskip("playwright.sync_api", reason="the playwright package is not installed "
                                   "(pip install -e '.[test]')")
    path = chromium_path()
    if path is None:
        pytest.skip("no Chromium found (apt-get install chromium, or set RPR_CHROMIUM to its path); "
                    "the browser tests drive the system's browser and never download one")
    with sync_api.sync_playwright() as p:
        # --no-sandbox: CI runs as root, where Chromium's sandbox refuses to start
        b = p.chromium.launch(executable_path=path, headless=True, args=["--no-sandbox"])
        try:
            yield b
        finally:
            b.close()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``rpr-serve`` in a subprocess on a loopback port."""

    def __init__(self, index_dir: Path, log_path: Path, admin_key: str | None = None):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.admin_key = admin_key
        self.current = index_dir  # what it serves now (an admin reload changes it)
        exe = Path(sys.executable).with_name("rpr-serve")
        cmd = [str(exe)] if exe.is_file() else [sys.executable, "-c", "import sys; from service.cli import main; sys.exit(main())"]
        env = {**os.environ, "RPR_LOG_JSON": "false", "RPR_LOG_LEVEL": "WARNING"}
        if admin_key:
            env["RPR_ADMIN_KEY"] = admin_key
        self.log_path = log_path
        self._log = log_path.open("w")
        self.proc = subprocess.Popen(cmd + ["--index", str(index_dir), "--host", "127.0.0.1",
                                            "--port", str(self.port), "--encode-workers", "1"],
                                     stdout=self._log, stderr=subprocess.STDOUT, env=env)

    def wait_ready(self, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"rpr-serve exited with {self.proc.returncode}: {self.log_path.read_text()[-2000:]}")
            try:
                if httpx.get(self.url + "/ready", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise AssertionError(f"rpr-serve was not ready in {timeout:.0f} s: {self.log_path.read_text()[-2000:]}")

    def reload(self, index_dir: Path) -> dict:
        r = httpx.post(self.url + "/admin/reload", params={"index_dir": str(index_dir)},
                       headers={"x-api-key": self.admin_key or ""}, timeout=120)
        assert r.status_code == 200, r.text
        return r.json()

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._log.close()

"""Start-up refuses a missing or mismatched index; settings come from env, file and flags."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from index.errors import IndexMismatchError
from model.errors import ConfigError
from service.app import create_app
from service.settings import load_settings

REPO = Path(__file__).resolve().parents[2]


def test_missing_index_stops_start_up_naming_the_folder(make_settings, encoder, tmp_path):
    app = create_app(make_settings(index_dir=tmp_path / "nope"), encoder=encoder)
    with pytest.raises(ConfigError, match="nope"), TestClient(app):
        pass


def test_mismatched_index_stops_start_up(make_settings, encoder, index_dirs):
    app = create_app(make_settings(index_dir=index_dirs[2]), encoder=encoder)
    with pytest.raises(IndexMismatchError, match="index_foreign"), TestClient(app):
        pass


def test_a_start_that_fails_after_warm_up_leaves_no_worker_threads(make_settings, encoder, monkeypatch):
    import threading
    import time

    from service.batcher import MicroBatcher

    async def broken_start(self):
        raise RuntimeError("the batcher could not start")

    monkeypatch.setattr(MicroBatcher, "start", broken_start)
    app = create_app(make_settings(encode_workers=2), encoder=encoder)
    with pytest.raises(RuntimeError, match="could not start"), TestClient(app):
        pass
    deadline = time.monotonic() + 10
    while any(t.name.startswith(("rpr-encode", "rpr-prepare")) for t in threading.enumerate()):
        assert time.monotonic() < deadline, [t.name for t in threading.enumerate()]
        time.sleep(0.05)


def test_settings_env_over_file_over_defaults(tmp_path, monkeypatch):
    f = tmp_path / "rpr.yaml"
    f.write_text("index_dir: /from/file\nmax_batch: 8\nport: 9000\n")
    monkeypatch.setenv("RPR_PORT", "9100")
    s = load_settings(f)
    assert s.index_dir == Path("/from/file") and s.max_batch == 8 and s.port == 9100
    assert load_settings(f, port=9200).port == 9200
    monkeypatch.setenv("RPR_SETTINGS_FILE", str(f))
    assert load_settings().max_batch == 8
    j = tmp_path / "rpr.json"
    j.write_text(json.dumps({"queue_size": 99}))
    assert load_settings(j).queue_size == 99


@pytest.mark.parametrize("content,match", [
    ("no_such_setting: 1\n", "no_such_setting"),
    ("max_batch: 0\n", "max_batch"),
    ("max_batch: 32\nqueue_size: 8\n", "queue_size"),
    ("- a list\n", "mapping"),
    ("log_level: loud\n", "log_level"),
])
def test_bad_settings_are_refused_at_start(tmp_path, content, match):
    f = tmp_path / "bad.yaml"
    f.write_text(content)
    with pytest.raises(ConfigError, match=match):
        load_settings(f)


def test_empty_admin_key_means_no_admin_route(monkeypatch):
    monkeypatch.setenv("RPR_ADMIN_KEY", "")
    assert load_settings().admin_key is None


def test_empty_variables_mean_unset_as_compose_passes_them(monkeypatch):
    from service.settings import default_encode_workers

    monkeypatch.setenv("RPR_ENCODE_WORKERS", "")  # docker/compose.yaml: ${RPR_ENCODE_WORKERS:-}
    monkeypatch.setenv("RPR_TORCH_THREADS", "2")
    s = load_settings()
    assert s.encode_workers == default_encode_workers() and s.torch_threads == 2
    monkeypatch.setenv("RPR_ENCODE_WORKERS", "x")
    with pytest.raises(ConfigError, match="encode_workers"):
        load_settings()


def _run(args, env_extra=None):
    env = {k: v for k, v in os.environ.items() if not k.startswith("RPR_")}
    env.update(env_extra or {})
    return subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)


def test_cli_version_and_check(index_dirs, tmp_path):
    r = _run([sys.executable, "-m", "service.cli", "--version"])
    assert r.returncode == 0 and r.stdout.startswith("rpr-serve ")
    r = _run([sys.executable, "-m", "service.cli", "--check", "--index", str(tmp_path / "absent")])
    assert r.returncode == 8 and "absent" in r.stderr and "config" in r.stderr
    r = _run([sys.executable, "-m", "service.cli", "--check"], {"RPR_INDEX_DIR": str(index_dirs[2])})
    assert r.returncode == 5 and "index_mismatch" in r.stderr


def test_docker_entrypoint_checks_and_dispatches(index_dirs, tmp_path):
    script = str(REPO / "docker" / "entrypoint.sh")
    py = {"RPR_PYTHON": sys.executable}
    r = _run(["bash", script, "serve", "--check"], {**py, "RPR_INDEX_DIR": str(index_dirs[0])})
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("ok: index ")
    r = _run(["bash", script, "serve"], {**py, "RPR_INDEX_DIR": str(tmp_path / "empty")})
    assert r.returncode == 2 and "no index" in r.stderr and "empty" in r.stderr
    r = _run(["bash", script, "build-index"], {**py, "RPR_MAP_DIR": str(tmp_path / "nomap"),
                                               "RPR_INDEX_DIR": str(tmp_path / "idx")})
    assert r.returncode == 2 and "nomap" in r.stderr
    r = _run(["bash", script, "echo", "passthrough"], py)
    assert r.returncode == 0 and r.stdout.strip() == "passthrough"


def test_docker_volume_is_the_folder_above_the_index():
    """The index folder is swapped in by rename, which a mount point cannot be: mount its parent."""
    import re

    import yaml

    dockerfile = (REPO / "Dockerfile").read_text()
    index_dir = Path(re.search(r"RPR_INDEX_DIR=(\S+)", dockerfile).group(1))
    volume = json.loads(re.search(r"^VOLUME (\[.*\])$", dockerfile, re.M).group(1))
    assert volume == [str(index_dir.parent)]
    entry = (REPO / "docker" / "entrypoint.sh").read_text()
    assert f"RPR_INDEX_DIR:-{index_dir}}}" in entry
    compose = yaml.safe_load((REPO / "docker" / "compose.yaml").read_text())
    for service in ("index", "serve"):
        mounts = [v.split(":")[1] for v in compose["services"][service]["volumes"] if v.startswith("index:")]
        assert mounts == [str(index_dir.parent)], (service, mounts)

"""Encoder workers: all torch work on their threads, with the configured thread count."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import pytest
import torch
from fastapi.testclient import TestClient

from model.errors import ConfigError
from service import app as app_module
from service.app import create_app
from service.settings import default_encode_workers
from tests.service.conftest import oxford_bytes, place_cloud, rotate_z

OCTET = {"content-type": "application/octet-stream"}


class _Spy:
    """The real encoder, recording which thread ran each call and its torch thread count."""

    def __init__(self, encoder):
        self._encoder = encoder
        self.calls: list[tuple[str, int]] = []
        self._lock = threading.Lock()

    def __getattr__(self, name):
        return getattr(self._encoder, name)

    def encode(self, clouds):
        with self._lock:
            self.calls.append((threading.current_thread().name, torch.get_num_threads()))
        return self._encoder.encode(clouds)


@pytest.mark.parametrize("workers,threads", [(2, 1), (1, 2)])
def test_encoding_runs_on_workers_with_the_configured_threads(make_settings, encoder, workers, threads):
    spy = _Spy(encoder)
    settings = make_settings(encode_workers=workers, torch_threads=threads)
    before = torch.get_num_threads()
    with TestClient(create_app(settings, encoder=spy)) as client:
        bodies = [oxford_bytes(rotate_z(place_cloud(i), 0.5 * i)) for i in range(4)]
        with ThreadPoolExecutor(4) as pool:  # concurrent clients
            answers = list(pool.map(lambda b: client.post("/localize", params={"format": "oxford"},
                                                           content=b, headers=OCTET), bodies))
        assert "rpr_encoders_busy" in client.get("/metrics").text
    assert [r.status_code for r in answers] == [200] * 4
    assert [r.json()["answer"]["submap_id"] for r in answers] == [0, 1, 2, 3]
    assert spy.calls and all(name.startswith("rpr-encode") and n == threads for name, n in spy.calls)
    assert len({name for name, _ in spy.calls}) <= workers
    assert torch.get_num_threads() == before  # the test's own thread is untouched


def test_the_encoder_is_loaded_on_an_encoder_worker(make_settings, encoder, monkeypatch):
    loaded_on = []

    def load(weights):
        loaded_on.append(threading.current_thread().name)
        return encoder

    monkeypatch.setattr(app_module, "_load_encoder", load)
    with TestClient(create_app(make_settings(encode_workers=1, torch_threads=1))) as client:
        assert client.get("/ready").json()["ready"] is True
    assert len(loaded_on) == 1 and loaded_on[0].startswith("rpr-encode")


def test_worker_settings_are_validated(make_settings):
    with pytest.raises(ConfigError, match="encode_workers"):
        make_settings(encode_workers=0)
    with pytest.raises(ConfigError, match="torch_threads"):
        make_settings(torch_threads=0)
    assert 1 <= default_encode_workers() <= 8
    assert make_settings().encode_workers == default_encode_workers()


def test_set_encoder_threads_refuses_zero():
    from model.encoder import set_encoder_threads

    with pytest.raises(ValueError, match="at least 1"):
        set_encoder_threads(0)

"""Inference: prepared clouds in, descriptors that obey :data:`model.spec.DESCRIPTOR_SPEC` out.

Checkpoints are plain dicts of tensors and primitives (``{"format", "config", "state_dict",
"meta"}``) loaded with ``torch.load(weights_only=True)``, so a weights file cannot run code.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import threading
import weakref
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

from model.errors import CheckpointError, PointCountError, ScanValueError
from model.network import NetworkConfig, RPRNet
from model.spec import DESCRIPTOR_SPEC, DescriptorSpec
from model.weights import DEFAULT_WEIGHTS

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "rpr-checkpoint/1"
SEEDED_INIT = 0  # the seed of the untrained network used when no weights exist


_LIVE: weakref.WeakSet[Encoder] = weakref.WeakSet()  # encoders whose pools a fork must forget
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=lambda: [enc._after_fork() for enc in list(_LIVE)])


def usable_cores(cgroup_root: Path = Path("/sys/fs/cgroup")) -> int:
    """The CPU cores this process may use: its affinity mask, capped by a cgroup CPU quota.

    A container started with ``--cpus 2`` on a 64-core host sees 64 cores in its affinity mask
    but may only use two; more workers than that would only fight over them.
    """
    try:
        cores = max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    quota = cpu_quota(cgroup_root)
    return max(1, min(cores, math.ceil(quota))) if quota else cores


def cpu_quota(cgroup_root: Path = Path("/sys/fs/cgroup")) -> float | None:
    """The cgroup CPU quota in cores (v2 ``cpu.max``, or v1 ``cpu.cfs_quota_us``), None if unlimited."""
    try:
        v2 = cgroup_root / "cpu.max"
        if v2.is_file():
            quota, period = v2.read_text().split()[:2]
            return None if quota == "max" else int(quota) / int(period)
        v1 = cgroup_root / "cpu"
        if (v1 / "cpu.cfs_quota_us").is_file():
            quota_us = int((v1 / "cpu.cfs_quota_us").read_text())
            return None if quota_us <= 0 else quota_us / int((v1 / "cpu.cfs_period_us").read_text())
    except (OSError, ValueError, ZeroDivisionError):
        pass  # unreadable or odd: no quota we can trust
    return None


def default_workers(cap: int = 8) -> int:
    """One single-threaded encoder worker per usable core, at most ``cap`` (~0.3 GB each at peak)."""
    return max(1, min(usable_cores(), cap))


def set_encoder_threads(n: int) -> None:
    """Use ``n`` intra-op threads for torch work started from the calling thread.

    Call it first thing in every thread that will run the encoder (a pool initializer). PyTorch's
    CPU build parallelises with OpenMP (libgomp), which gives each native thread that calls into
    torch its own team. Once the teams hold more threads than there are cores, libgomp stops
    spin-waiting between the network's many small parallel regions and every region pays a
    futex wake-up: two 2-thread teams on 2 cores encoded at 66 ms a cloud where one team did
    44 ms. One-thread workers have no team at all, so ``cores`` of them run side by side.
    """
    if n < 1:
        raise ValueError(f"thread count must be at least 1, found {n}")
    torch.set_num_threads(n)


def state_digest(state_dict: dict[str, torch.Tensor]) -> str:
    """sha256 over the tensors' names, shapes and bytes: the identity of a set of weights.

    Digesting the tensors (not the file) keeps the digest stable across re-saves.
    """
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name].detach().cpu().contiguous()
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(str(t.dtype).encode())
        h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.float().numpy().tobytes())
    return h.hexdigest()


def save_checkpoint(path: str | Path, model: RPRNet, meta: dict | None = None,
                    extra: dict | None = None) -> None:
    """Write weights with their config (and optional training state) as a safe checkpoint."""
    payload = {"format": CHECKPOINT_FORMAT, "config": model.config.to_dict(),
               "state_dict": model.state_dict(), "meta": meta or {}}
    payload.update(extra or {})
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)  # atomic: an interrupted save never leaves a truncated checkpoint


def load_checkpoint(path: str | Path) -> dict:
    """Read a checkpoint written by :func:`save_checkpoint` (``weights_only``: no code runs)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such weights file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise CheckpointError(f"{path}: not a loadable weights-only checkpoint ({exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(f"{path}: expected a checkpoint of format {CHECKPOINT_FORMAT!r}, found {found!r}")
    return payload


class Encoder:
    """RPR-Net in inference mode.

    Args:
        model: the network (put in eval mode here).
        source: where the weights came from (a path, or ``"seeded-init"``), for logs and manifests.
        chunk: clouds per forward pass; small chunks keep the gathered neighbour features in
            cache and are faster per cloud on a CPU than one large batch.
        workers: threads encoding chunks of one ``encode`` call side by side, each with one torch
            thread (see :func:`set_encoder_threads`); 1 encodes in the calling thread with its
            torch threads. On 2 cores two 1-thread workers encode ~1.4 times as many clouds per
            second as one 2-thread call (bench/encoder.py). Leave it at 1 where the caller
            already runs encoders side by side (the service's workers).
    """

    spec: DescriptorSpec = DESCRIPTOR_SPEC

    def __init__(self, model: RPRNet, source: str = "seeded-init", chunk: int = 2, workers: int = 1):
        if model.config.out_dim != self.spec.dim:
            raise CheckpointError(f"network out_dim {model.config.out_dim} does not match the descriptor "
                                  f"spec's dimension {self.spec.dim}")
        self.model = model.eval()
        self.source = source
        self.chunk = max(1, chunk)
        self._pool: ThreadPoolExecutor | None = None
        self._pool_lock = threading.Lock()
        self.workers = workers  # validated by the property
        _LIVE.add(self)
        self.weights_digest = state_digest(model.state_dict())

    @property
    def workers(self) -> int:
        """Threads that encode one call's chunks side by side (1: the calling thread only)."""
        return self._workers

    @workers.setter
    def workers(self, n: int) -> None:
        if n < 1:
            raise ValueError(f"workers must be at least 1, found {n}")
        with self._pool_lock:
            self._workers = int(n)
            if self._pool is not None and self._pool._max_workers != self._workers:
                self._pool.shutdown(wait=False)  # the next call makes one of the new size
                self._pool = None

    def close(self) -> None:
        """Release the worker threads (a later ``encode`` starts them again)."""
        with self._pool_lock:
            if self._pool is not None:
                self._pool.shutdown(wait=True)
                self._pool = None

    def _after_fork(self) -> None:
        # a forked child inherits the pool object but none of its threads: start afresh
        self._pool = None
        self._pool_lock = threading.Lock()

    @property
    def config(self) -> dict:
        """The network's configuration as a plain dict."""
        return self.model.config.to_dict()

    @property
    def n_points(self) -> int:
        return self.model.config.n_points

    @classmethod
    def from_pretrained(cls, weights: str | Path | None = None, **kwargs) -> Encoder:
        """Load weights from a checkpoint; ``None`` takes the packaged weights, else a seeded init."""
        if weights is None and DEFAULT_WEIGHTS.is_file():
            weights = DEFAULT_WEIGHTS
        if weights is None:
            log.warning("no weights given and none packaged: using the untrained network seeded with %d",
                        SEEDED_INIT)
            return cls.from_config(NetworkConfig(), seed=SEEDED_INIT, **kwargs)
        payload = load_checkpoint(weights)
        config = NetworkConfig.from_dict(payload["config"])
        model = RPRNet(config)
        try:
            model.load_state_dict(payload["state_dict"])
        except RuntimeError as exc:
            raise CheckpointError(f"{weights}: weights do not fit their config ({exc})") from None
        log.info("loaded RPR-Net weights from %s", weights)
        return cls(model, source=str(weights), **kwargs)

    @classmethod
    def from_config(cls, config: NetworkConfig | dict | None = None, seed: int = SEEDED_INIT,
                    **kwargs) -> Encoder:
        """An untrained network with a seeded initialisation (deterministic weights)."""
        if isinstance(config, dict):
            config = NetworkConfig.from_dict(config)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = RPRNet(config)
        return cls(model, source=f"seeded-init:{seed}", **kwargs)

    def _check(self, clouds: np.ndarray) -> np.ndarray:
        clouds = np.asarray(clouds, dtype=np.float64)
        if clouds.ndim != 3 or clouds.shape[1:] != (self.n_points, 3):
            raise PointCountError(f"expected prepared clouds of shape (n, {self.n_points}, 3), "
                                  f"found {clouds.shape}; run model.preprocess.prepare first")
        if not np.isfinite(clouds).all():
            raise ScanValueError("prepared clouds hold NaN or infinite coordinates")
        return clouds

    def encode(self, clouds: np.ndarray | list[np.ndarray]) -> np.ndarray:
        """Descriptors of prepared clouds: (n, 4096, 3) -> (n, 256) float32, unit norm."""
        if isinstance(clouds, list):
            clouds = np.stack(clouds) if clouds else np.zeros((0, self.n_points, 3))
        clouds = self._check(clouds)
        out = np.zeros((len(clouds), self.spec.dim), dtype=np.float32)
        starts = range(0, len(clouds), self.chunk)
        if self.workers > 1 and len(clouds) > self.chunk:
            parts = self._worker_pool().map(lambda s: self._encode_chunk(clouds[s:s + self.chunk]), starts)
            for start, part in zip(starts, parts, strict=True):
                out[start:start + len(part)] = part
            return out
        # within one thread, sequential on purpose: computing the next chunk's neighbourhoods in
        # a helper thread while the network runs was measured 25% slower per cloud
        for start in starts:
            part = clouds[start:start + self.chunk]
            out[start:start + len(part)] = self._encode_chunk(part)
        return out

    def _encode_chunk(self, part: np.ndarray) -> np.ndarray:
        with torch.inference_mode():  # thread-local: entered in whichever thread runs the chunk
            return self.model(torch.from_numpy(part), self.model.geometry(part)).numpy()

    def _worker_pool(self) -> ThreadPoolExecutor:
        with self._pool_lock:
            if self._pool is None:
                # The workers' torch.set_num_threads(1) also lowers torch's process-wide default,
                # which a thread adopts the first time it runs torch. Touch torch here first so
                # the calling thread keeps its own count; threads that first run torch after
                # this start with one thread.
                torch.get_num_threads()
                self._pool = ThreadPoolExecutor(self.workers, thread_name_prefix="rpr-encoder",
                                                initializer=set_encoder_threads, initargs=(1,))
            return self._pool

    def encode_one(self, cloud: np.ndarray) -> np.ndarray:
        """Descriptor of one prepared (4096, 3) cloud."""
        return self.encode(np.asarray(cloud)[None])[0]

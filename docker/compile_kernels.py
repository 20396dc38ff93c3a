"""Compile the numba kernels of a request once, at image build time (``NUMBA_CACHE_DIR``).

The service's own warm-up encodes one cloud; a scan's first request also compiles the
preprocessing and registration kernels, which took ~30 s in the container on a loaded 2-core
machine (measured in tests/image) with no cache: the image's code is read-only for its user, so
numba could not keep what it compiled. This runs a synthetic street scan through ``prepare``
(both gravity modes), the encoder and registration, leaving their compiled forms in the cache.
"""

from __future__ import annotations

import time

import numpy as np


def street_scan(seed: int = 0, n: int = 30000) -> np.ndarray:
    """A ground plane with walls and posts around the sensor: enough structure for every stage."""
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-35, 35, (n // 2, 2)), rng.normal(-1.7, 0.02, n // 2)]
    k = n // 4
    walls = np.c_[rng.uniform(-30, 30, k), rng.choice([-8.0, 9.0], k), rng.uniform(-1.7, 4, k)]
    posts = np.c_[rng.integers(-6, 6, n - n // 2 - k) * 5.0 + rng.normal(0, 0.15, n - n // 2 - k),
                  rng.normal(4.0, 0.15, n - n // 2 - k), rng.uniform(-1.7, 2.5, n - n // 2 - k)]
    return np.vstack([ground, walls, posts]).astype(np.float32)


def main() -> None:
    from model.encoder import Encoder
    from model.errors import RprError
    from model.preprocess import PrepareConfig, prepare
    from registration import prepare as prepare_registration
    from registration import register

    t0 = time.perf_counter()
    scan = street_scan()
    encoder = Encoder.from_pretrained(weights=None)
    clouds = [prepare(scan, PrepareConfig(gravity=g)) for g in ("known", "unknown")]
    encoder.encode(np.stack(clouds))
    turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=np.float32)
    try:
        register(prepare_registration(scan @ turn.T), prepare_registration(scan))
    except RprError as exc:  # a kernel that ran before the error is compiled all the same
        print(f"compile_kernels: registration of the synthetic scan: {exc}")
    print(f"compile_kernels: done in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()

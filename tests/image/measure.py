"""Image size and start-up time (to /ready), the slim image against one with every extra.

    .venv/bin/python -m tests.image.measure --indexes INDEXES [--starts 3]

INDEXES is the folder above an index (``rpr-index build MAP --out INDEXES/map``). Builds, with
podman and layer caching, ``localhost/rpr:latest`` (the Dockerfile as it is: the default install)
and ``localhost/rpr:extras`` (``RPR_EXTRAS=sim,train``, as the image was before), then starts each
``--starts`` times, alternating, and prints a table. Start-up is from ``podman run`` to the first
200 from ``/ready`` (polled every 0.1 s from the host) and to the first passing HEALTHCHECK.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import httpx

from tests.image import podman_env
from tests.image.podman_env import podman


def start_once(tag: str, indexes: Path) -> tuple[float, float]:
    name, port = "rpr-image-measure", podman_env.free_port()
    podman_env.remove(name)
    t0 = time.monotonic()
    podman("run", "-d", "--name", name, "-p", f"127.0.0.1:{port}:8000", "-v",
           f"{indexes}:/data/indexes:ro", tag)
    try:
        while True:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/ready", timeout=1).status_code == 200:
                    ready = time.monotonic() - t0
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() - t0 > 300:
                raise RuntimeError(f"{tag}: not ready after 300 s")
            time.sleep(0.1)
        podman_env.wait_healthy(name, poll=0.1)
        return ready, time.monotonic() - t0
    finally:
        podman_env.remove(name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--indexes", type=Path, required=True, help="the folder above an index")
    ap.add_argument("--starts", type=int, default=3)
    args = ap.parse_args()
    if not (args.indexes / "map" / "manifest.json").is_file():
        raise SystemExit(f"{args.indexes}: expected an index at map/ (manifest.json), found none")
    podman_env.ensure_installed()
    base = podman_env.ensure_debian_base()
    podman_env.stage_torch_wheel()
    images = {"extras (sim,train): before": ("localhost/rpr:extras", "sim,train"),
              "default install: after": (podman_env.IMAGE, "")}
    built = {k: podman_env.build(tag, base=base, extras=extras) for k, (tag, extras) in images.items()}
    starts: dict[str, list[tuple[float, float]]] = {k: [] for k in images}
    for _ in range(args.starts):
        for k, (tag, _) in images.items():
            starts[k].append(start_once(tag, args.indexes))
    print(f"| image | size MB | to /ready s (median of {args.starts}) | to healthy s | build s |")
    print("|---|---|---|---|---|")
    for k in images:
        ready = statistics.median(s[0] for s in starts[k])
        healthy = statistics.median(s[1] for s in starts[k])
        print(f"| {k} | {built[k]['size_bytes'] / 1e6:.0f} | {ready:.1f} | {healthy:.1f} | "
              f"{built[k]['seconds']:.0f} |")
    print("all starts (ready, healthy):", {k: [(round(a, 1), round(b, 1)) for a, b in v]
                                           for k, v in starts.items()})


if __name__ == "__main__":
    main()

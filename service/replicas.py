"""Replicated serving: ``rpr-serve --replicas N`` runs N server processes behind one address.

**How.** The supervisor (the ``rpr-serve`` process) binds the listening socket once and starts
N replica processes (``spawn``) that accept on that same socket, the pre-fork model of
gunicorn and ``uvicorn --workers``: the kernel hands each new connection to one replica, an
idle one first in practice (it is the one waiting in ``accept``). Each replica is the whole
service (its encoder, its batcher, the index memory-mapped, so the index's pages are shared
through the page cache). The supervisor restarts a replica that dies and, on SIGTERM or
SIGINT, passes the signal on and waits for the replicas to finish what they accepted.

Why not Ray Serve: the service is CPU-bound per request and needs no cluster to run; a
shared socket costs no proxy hop and no extra dependency, and the same image scales across
hosts behind any TCP or HTTP load balancer (one ``rpr-serve --replicas`` per host).

**Rolling index reload.** Each replica polls its index folder's manifest (``watch_index_s``,
2 s by default with replicas). ``rpr-index build`` swaps a rebuilt folder in atomically, so a
new ``index_id`` there means a new generation. A replica that sees one takes the replicas'
reload lock (an ``flock``: one replica reloads at a time, so their loading spikes never
coincide and the others keep answering at full speed), opens the new index, swaps it in (its
requests in flight finish on the old one) and lets go. ``GET /ready`` says which replica
answered (``replica``), the generation it serves (``index_id``) and the one on disk
(``index_on_disk``): they differ while a reload is pending, or when the new folder could not
be opened (the replica keeps the old one and logs why).
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import json
import logging
import multiprocessing
import os
import signal
import socket
import sys
import tempfile
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from model.errors import RprError

if TYPE_CHECKING:
    from service.runtime import Runtime
    from service.settings import ServiceSettings

log = logging.getLogger("rpr.service")

DEFAULT_WATCH_S = 2.0  # the manifest poll of a replica when watch_index_s is not set
RESTART_LIMIT = 5  # replica deaths within RESTART_WINDOW_S after which the supervisor gives up
RESTART_WINDOW_S = 60.0


def manifest_index_id(index_dir: Path) -> str | None:
    """The ``index_id`` in ``index_dir/manifest.json``, or None while it cannot be read."""
    try:
        return str(json.loads((Path(index_dir) / "manifest.json").read_text())["index_id"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


@contextlib.asynccontextmanager
async def reload_turn(lock_file: Path | None, poll_s: float = 0.05) -> AsyncIterator[None]:
    """Hold the replicas' reload lock (none configured: a single server needs no turn).

    Polled with a non-blocking ``flock`` so the event loop never blocks while another replica
    reloads; the kernel releases the lock if the holder dies.
    """
    if lock_file is None:
        yield
        return
    fd = os.open(lock_file, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                await asyncio.sleep(poll_s)
        try:
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


async def reload_configured_index(rt: Runtime) -> str:
    """Open the configured index folder again and swap it in; returns the new ``index_id``.

    Raises:
        RprError: the folder does not open for this encoder (the old index stays).
    """
    from service.runtime import open_index

    async with rt.reload_lock:
        new = await rt.run(open_index, rt.settings.index_dir, rt.encoder)
        if not rt.ready:
            new.close()
            raise RuntimeError("the service is shutting down")
        old = rt.swap_index(new)
    log.info("index reloaded", extra={"previous_index_id": getattr(old, "index_id", None),
                                      "index_id": new.index_id, "replica": rt.replica,
                                      "index_dir": str(rt.settings.index_dir)})
    return new.index_id


async def watch_index(rt: Runtime, interval_s: float) -> None:
    """Reload the configured index whenever its folder holds a new generation (runs until cancelled).

    It reacts to a change of the folder's ``index_id``, not to a difference from the index
    served: an admin reload of another folder stays until the configured one is rebuilt, and
    a generation that failed to open is not tried again every poll.
    """
    folder = rt.settings.index_dir
    # start from the generation opened at start-up: a rebuild that landed since is seen at once
    seen = rt.index.index_id if rt.index is not None else None
    while True:
        now = await asyncio.to_thread(manifest_index_id, folder)
        if now is None or now == seen:
            await asyncio.sleep(interval_s)
            continue
        seen = rt.index_on_disk = now
        try:
            t0 = time.time()
            async with reload_turn(rt.settings.reload_lock):
                started = time.time()
                if rt.index is not None and rt.index.index_id == now:
                    continue
                await reload_configured_index(rt)
                log.info("reload turn", extra={"replica": rt.replica, "index_id": now, "waited_s": round(started - t0, 3),
                                               "turn_start": started, "turn_end": time.time()})
        except (RprError, RuntimeError) as exc:
            log.error("index not reloaded: the new generation in the index folder does not open",
                      extra={"index_id": now, "error": str(exc), "replica": rt.replica})
        except Exception:  # never let one bad generation stop the watcher
            log.exception("index not reloaded", extra={"index_id": now, "replica": rt.replica})


# ------------------------------------------------------------------ the supervisor

def replica_settings(settings: ServiceSettings, replicas: int, lock_file: Path) -> ServiceSettings:
    """Each replica's settings: the index watched, the shared reload lock, and the cores split
    between the replicas (encoder workers, verification threads) unless set explicitly."""
    update: dict[str, Any] = {"reload_lock": lock_file}
    if settings.watch_index_s is None:
        update["watch_index_s"] = DEFAULT_WATCH_S
    if "encode_workers" not in settings.model_fields_set:  # the cores are shared by the replicas
        from model.encoder import default_workers

        update["encode_workers"] = max(1, default_workers() // replicas)
    if "verify_threads" not in settings.model_fields_set:  # likewise registration's threads
        update["verify_threads"] = max(1, settings.verify_threads // replicas)
    return settings.model_copy(update=update)


def _bind(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.listen(2048)
    sock.set_inheritable(True)
    return sock


def _replica_main(settings: ServiceSettings, sock: socket.socket, replica: str) -> None:
    """A replica process: the whole service, accepting on the supervisor's socket."""
    import uvicorn

    from service.app import create_app
    from service.logs import configure_logging

    configure_logging(settings.log_level, settings.log_json)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the supervisor turns Ctrl-C into SIGTERM
    app = create_app(settings, replica=replica)
    config = uvicorn.Config(app, log_config=None, access_log=False,
                            timeout_graceful_shutdown=settings.shutdown_grace_s)
    server = uvicorn.Server(config)
    server.run(sockets=[sock])
    sys.exit(0 if server.started else 2)


def serve_replicas(settings: ServiceSettings, replicas: int) -> int:
    """Run ``replicas`` servers on one listening socket until SIGTERM/SIGINT; the exit status.

    0 after a clean stop; 2 when the replicas keep failing to start (the same status as a
    single server whose start fails) or die more than :data:`RESTART_LIMIT` times a minute.
    """
    sock = _bind(settings.host, settings.port)
    host, port = sock.getsockname()[:2]
    lock_dir = tempfile.mkdtemp(prefix="rpr-replicas-")
    lock_file = Path(lock_dir) / "reload.lock"
    per_replica = replica_settings(settings, replicas, lock_file)
    ctx = multiprocessing.get_context("spawn")
    stopping = False

    def start(i: int):
        p = ctx.Process(target=_replica_main, args=(per_replica, sock, f"{i + 1}/{replicas}"),
                        name=f"rpr-replica-{i + 1}", daemon=False)
        p.start()
        return p

    def stop(signum, frame) -> None:
        nonlocal stopping
        stopping = True

    old = {s: signal.signal(s, stop) for s in (signal.SIGTERM, signal.SIGINT)}
    procs = [start(i) for i in range(replicas)]
    log.info("serving replicas", extra={"replicas": replicas, "url": f"http://{host}:{port}",
                                        "encode_workers": per_replica.encode_workers,
                                        "watch_index_s": per_replica.watch_index_s})
    print(f"rpr-serve: {replicas} replicas on http://{host}:{port}", file=sys.stderr, flush=True)
    deaths: list[float] = []
    status = 0
    try:
        while not stopping:
            time.sleep(0.2)
            for i, p in enumerate(procs):
                if p.is_alive() or stopping:
                    continue
                now = time.monotonic()
                deaths = [t for t in deaths if now - t < RESTART_WINDOW_S] + [now]
                log.error("replica exited; restarting it", extra={"replica": f"{i + 1}/{replicas}",
                                                                  "exitcode": p.exitcode})
                if len(deaths) > RESTART_LIMIT:
                    log.error("replicas keep exiting: stopping", extra={"deaths": len(deaths)})
                    status, stopping = 2, True
                    break
                procs[i] = start(i)
    finally:
        for p in procs:
            if p.is_alive() and p.pid is not None:
                os.kill(p.pid, signal.SIGTERM)
        deadline = time.monotonic() + settings.shutdown_grace_s + 10
        for p in procs:
            p.join(timeout=max(0.1, deadline - time.monotonic()))
            if p.is_alive():
                p.kill()
                p.join()
        for s, h in old.items():
            signal.signal(s, h)
        sock.close()
        with contextlib.suppress(OSError):
            lock_file.unlink()
            os.rmdir(lock_dir)
    return status

"""``rpr-serve``: start the localisation service (a thin layer over :func:`service.app.create_app`)."""

from __future__ import annotations

import argparse
import sys

from model.errors import EXIT_HELP, exit_code


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rpr-serve",
        description="Serve POST /localize over a map index. Settings come from RPR_* environment "
                    "variables and an optional settings file; flags override both.",
        epilog=EXIT_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="store_true", help="print the version and exit")
    p.add_argument("--index", dest="index_dir", help="index folder (RPR_INDEX_DIR)")
    p.add_argument("--weights", help="encoder checkpoint (RPR_WEIGHTS); default packaged or seeded")
    p.add_argument("--host", help="bind address (RPR_HOST, default 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (RPR_PORT, default 8000; 0 = any free port)")
    p.add_argument("--settings", help="YAML or JSON settings file (RPR_SETTINGS_FILE)")
    p.add_argument("--encode-workers", type=int,
                   help="encoder calls side by side (RPR_ENCODE_WORKERS, default: the cores, at most 8)")
    p.add_argument("--torch-threads", type=int,
                   help="torch threads per encoder call (RPR_TORCH_THREADS, default 1); "
                        "--encode-workers 1 --torch-threads 2 answers a lone request soonest")
    p.add_argument("--replicas", type=int,
                   help="server processes sharing the address (RPR_REPLICAS, default 1); each watches "
                        "the index folder and reloads a rebuilt index, one replica at a time")
    p.add_argument("--watch-index", type=float, dest="watch_index_s", metavar="SECONDS",
                   help="poll the index folder this often and reload a rebuilt index (RPR_WATCH_INDEX_S; "
                        "default 2 with --replicas, else off)")
    p.add_argument("--check", action="store_true",
                   help="load the encoder and the index, report, and exit (0 when they fit)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Parse flags, validate settings, then run uvicorn (or only check with ``--check``).

    Exit codes: 0 fine, 2 bad settings or a missing/mismatched index or weights.
    """
    args = _parser().parse_args(argv)
    if args.version:
        from model import __version__

        print(f"rpr-serve {__version__}")
        return 0

    from model.errors import RprError
    from service.logs import configure_logging
    from service.settings import load_settings

    try:
        settings = load_settings(args.settings, index_dir=args.index_dir, weights=args.weights,
                                 host=args.host, port=args.port, encode_workers=args.encode_workers,
                                 torch_threads=args.torch_threads, replicas=args.replicas,
                                 watch_index_s=args.watch_index_s)
        configure_logging(settings.log_level, settings.log_json)
        settings.check_paths()
        if args.check:
            return _check(settings)
    except RprError as exc:
        print(f"rpr-serve: {exc.code}: {exc}", file=sys.stderr)
        return exit_code(exc)

    if settings.replicas > 1:
        from service.replicas import serve_replicas

        return serve_replicas(settings, settings.replicas)

    import uvicorn

    from service.app import create_app

    app = create_app(settings)
    # One process: the encoder and the index are loaded once; concurrency comes from the
    # encoder workers and from batching.
    config = uvicorn.Config(app, host=settings.host, port=settings.port, log_config=None,
                            access_log=False,
                            timeout_graceful_shutdown=settings.shutdown_grace_s)
    server = uvicorn.Server(config)
    server.run()
    # uvicorn swallows lifespan start-up errors into a flag; make a failed start visible.
    return 0 if server.started else 2


def _check(settings) -> int:
    from service.runtime import load_encoder, open_index

    encoder = load_encoder(settings.weights)
    index = open_index(settings.index_dir, encoder)
    info = index.info()
    print(f"ok: index {index.index_id} at {settings.index_dir} ({info.get('count')} submaps, "
          f"{info.get('kind')}), weights {encoder.weights_digest[:12]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

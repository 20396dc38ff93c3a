#!/usr/bin/env bash
# Container entrypoint.
#   serve [rpr-serve flags]   check that an index is mounted, then serve it (default)
#   build-index [flags]       build RPR_INDEX_DIR from the map in RPR_MAP_DIR
#   anything else             run it as a command (a shell, a one-off script)
set -euo pipefail

PY="${RPR_PYTHON:-python}"
INDEX_DIR="${RPR_INDEX_DIR:-/data/indexes/map}"
MAP_DIR="${RPR_MAP_DIR:-/data/map}"
export RPR_INDEX_DIR="$INDEX_DIR"

cmd="${1:-serve}"
[ "$#" -gt 0 ] && shift

case "$cmd" in
  serve)
    if [ ! -f "$INDEX_DIR/manifest.json" ]; then
      echo "entrypoint: no index at $INDEX_DIR (no manifest.json); mount one there or run build-index first" >&2
      exit 2
    fi
    export RPR_HOST="${RPR_HOST:-0.0.0.0}"
    exec "$PY" -m service.cli "$@"
    ;;
  build-index)
    if [ ! -d "$MAP_DIR" ]; then
      echo "entrypoint: no map at $MAP_DIR; mount a map folder there (see rpr-index build --help)" >&2
      exit 2
    fi
    exec "$PY" -m index.cli build "$MAP_DIR" --out "$INDEX_DIR" "$@"
    ;;
  *)
    exec "$cmd" "$@"
    ;;
esac

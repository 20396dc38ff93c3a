# Build the index from a map folder, then serve it.
#   RPR_MAP=/path/to/map docker compose -f docker/compose.yaml up
# The map folder is any layout `rpr-index build` reads (e.g. the output of `rpr-data synth`).
services:
  index:
    build: { context: .., dockerfile: Dockerfile }
    image: rpr:latest
    command: ["build-index"]
    volumes:
      - ${RPR_MAP:-../data/map}:/data/map:ro
      - index:/data/indexes   # the index is /data/indexes/map (see the Dockerfile)
    restart: "no"

  serve:
    image: rpr:latest
    command: ["serve"]
    stop_grace_period: 40s                # past RPR_SHUTDOWN_GRACE_S (30): answers in flight finish
    depends_on:
      index: { condition: service_completed_successfully }
    environment:
      RPR_ADMIN_KEY: ${RPR_ADMIN_KEY:-}   # empty: the admin reload route is off
      RPR_LOG_LEVEL: ${RPR_LOG_LEVEL:-INFO}
      # encoder workers default to the cores the container may use (affinity, capped by its CPU quota)
      RPR_ENCODE_WORKERS: ${RPR_ENCODE_WORKERS:-}
      RPR_TORCH_THREADS: ${RPR_TORCH_THREADS:-1}
      # server processes sharing port 8000 (service/replicas.py); each reloads an index that
      # `docker compose run --rm index` rebuilt, one replica at a time; GET /ready names the replica
      RPR_REPLICAS: ${RPR_REPLICAS:-1}
    ports:
      - "${RPR_PORT:-8000}:8000"
    volumes:
      - index:/data/indexes:ro
    restart: unless-stopped

volumes:
  index:

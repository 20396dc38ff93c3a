"""The HTTP localisation service: FastAPI app, micro-batcher, settings, metrics, CLI and demo."""

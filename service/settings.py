"""The service's settings: environment variables (prefix ``RPR_``) over an optional file.

Precedence, highest first: keyword arguments, ``RPR_*`` environment variables, the settings
file (YAML or JSON, named by ``RPR_SETTINGS_FILE`` or passed to :func:`load_settings`), defaults.
"""

from __future__ import annotations

import json
import os
import re
from contextvars import ContextVar
from pathlib import Path
from typing import Annotated, Any

import yaml
from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, PydanticBaseSettingsSource, SettingsConfigDict

from model.errors import ConfigError

# The file chosen by load_settings(); a context variable so concurrent loads do not interfere.
_SETTINGS_FILE: ContextVar[Path | None] = ContextVar("rpr_settings_file", default=None)
# A browser origin: scheme, host, optional port, nothing after (CORS compares them exactly).
_ORIGIN = re.compile(r"https?://(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.\-]+)(:\d{1,5})?/?")


class _FileSource(PydanticBaseSettingsSource):
    """Values from a YAML or JSON settings file; unknown keys are refused by the model."""

    def __init__(self, settings_cls: type[BaseSettings]):
        super().__init__(settings_cls)
        path = _SETTINGS_FILE.get() or (Path(os.environ["RPR_SETTINGS_FILE"])
                                        if os.environ.get("RPR_SETTINGS_FILE") else None)
        self.data: dict[str, Any] = _read_file(path) if path else {}

    def get_field_value(self, field, field_name):  # noqa: D102 - required by the base class
        return self.data.get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        return dict(self.data)


def _read_file(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"settings file {path}: cannot be read ({exc.strerror})") from None
    try:
        data = json.loads(text) if path.suffix.lower() == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise ConfigError(f"settings file {path}: not valid {path.suffix or 'YAML'} ({exc})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"settings file {path}: expected a mapping of settings, found {type(data).__name__}")
    return data


def _default_more_k() -> int:
    from index.verification import DEFAULT_VERIFY_MORE_K

    return DEFAULT_VERIFY_MORE_K


def default_encode_workers() -> int:
    """One single-threaded encoder worker per usable core, at most 8 (each holds ~0.3 GB at peak).

    Measured on 2 cores (bench/load.py): two 1-thread workers serve more requests per second
    under load than one 2-thread worker, which is faster only for a lone request.
    """
    from model.encoder import default_workers

    return default_workers()


class ServiceSettings(BaseSettings):
    """Everything the service reads at start; validated before anything is loaded."""

    # env_ignore_empty: `RPR_X=` (compose's `${RPR_X:-}`) means "not set", not an empty value
    model_config = SettingsConfigDict(env_prefix="RPR_", extra="forbid", validate_default=True,
                                      env_ignore_empty=True)

    index_dir: Path = Field(Path("index_data"), description="folder written by `rpr-index build`")
    weights: Path | None = Field(None, description="encoder checkpoint; none = packaged or seeded")
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    max_body_bytes: int = Field(64 * 2**20, ge=1024, description="larger bodies get 413")
    max_points: int = Field(1_000_000, ge=1, description="scans with more points get 422")
    max_batch_files: int = Field(32, ge=1, le=1024, description="scans per /localize/batch")
    max_batch: int = Field(16, ge=1, le=256, description="clouds per encoder call")
    max_wait_ms: float = Field(2.0, ge=0.0, le=1000.0,
                               description="wait to fill a batch (one encoder worker only: with "
                                           "several, a request goes to an idle worker at once)")
    queue_size: int = Field(64, ge=1, description="clouds waiting to be encoded; past it, 503")
    retry_after_s: int = Field(1, ge=1, description="Retry-After sent with 503")
    prepare_threads: int = Field(2, ge=1, le=64, description="threads parsing and preprocessing")
    encode_workers: int = Field(default_factory=lambda: default_encode_workers(), ge=1, le=64,
                                description="encoder calls running side by side (default: the cores, at most 8)")
    torch_threads: int = Field(1, ge=1, le=64, description="torch threads inside each encoder call")
    verify_more_k: int = Field(default_factory=lambda: _default_more_k(), ge=0, le=50,
                               description="where a request's top verify_k leave its scan unknown, also "
                               "register the search's candidates up to this rank (0: never)")
    verify_threads: int = Field(2, ge=1, le=64, description="threads registering one request's "
                                "candidates side by side (POST /localize with verify=true)")
    shutdown_grace_s: int = Field(30, ge=1, le=3600, description="on SIGTERM, how long requests in "
                                  "flight may take to finish before the server stops (verified "
                                  "answers take ~0.1-0.5 s each on 2 cores; a full queue needs more)")
    admin_key: SecretStr | None = Field(None, description="enables POST /admin/reload")
    reload_root: Path | None = Field(None, description="the folder /admin/reload may open indexes "
                                     "under; default: the folder holding index_dir")
    replicas: int = Field(1, ge=1, le=64, description="server processes on one address (rpr-serve "
                          "--replicas; see service/replicas.py): each is the whole service")
    watch_index_s: float | None = Field(None, ge=0.1, le=3600, description="poll index_dir's manifest "
                                        "this often and reload a rebuilt index (one replica at a time); "
                                        "default: 2 s with replicas, off for one server")
    reload_lock: Path | None = Field(None, description="the file replicas lock in turn to reload "
                                     "(set by the supervisor of --replicas)")
    log_level: str = "INFO"
    log_json: bool = True
    # NoDecode: RPR_CORS_ORIGINS is a comma-separated list, not JSON (see _origins)
    cors_origins: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="browser origins allowed to call the API (CORS), "
        "e.g. https://dash.example:8443; none by default; '*' allows any")

    @classmethod
    def settings_customise_sources(cls, settings_cls, init_settings, env_settings, dotenv_settings,
                                   file_secret_settings):
        return init_settings, env_settings, _FileSource(settings_cls)

    @field_validator("log_level")
    @classmethod
    def _level(cls, v: str) -> str:
        v = v.upper()
        if v not in ("DEBUG", "INFO", "WARNING", "ERROR"):
            raise ValueError(f"expected DEBUG, INFO, WARNING or ERROR, found {v!r}")
        return v

    @field_validator("cors_origins", mode="before")
    @classmethod
    def _origins(cls, v: Any) -> Any:
        if isinstance(v, str):  # from the environment: "https://a.example,https://b.example"
            v = [part for part in (p.strip() for p in v.split(",")) if part]
        if isinstance(v, list):
            for origin in v:
                if origin != "*" and not _ORIGIN.fullmatch(str(origin)):
                    raise ValueError(f"expected origins like https://host[:port] (no path) or '*', found {origin!r}")
            return [str(o).rstrip("/") for o in v]
        return v

    @field_validator("admin_key")
    @classmethod
    def _key(cls, v: SecretStr | None) -> SecretStr | None:
        # An empty key would let an empty header in: treat it as "not configured".
        return v if v is not None and v.get_secret_value() else None

    @model_validator(mode="after")
    def _queue_holds_a_batch(self) -> ServiceSettings:
        if self.queue_size < self.max_batch:
            raise ValueError(f"queue_size ({self.queue_size}) must be at least max_batch ({self.max_batch})")
        return self

    def check_paths(self) -> None:
        """Refuse to start on an index folder or weights file that is not there.

        Raises:
            ConfigError: naming the missing path.
        """
        if not self.index_dir.is_dir():
            raise ConfigError(f"index folder {self.index_dir} does not exist; expected the output of "
                              f"`rpr-index build MAP_DIR --out {self.index_dir}` (set RPR_INDEX_DIR)")
        if self.weights is not None and not self.weights.is_file():
            raise ConfigError(f"weights file {self.weights} does not exist (set RPR_WEIGHTS or leave it unset)")


def load_settings(settings_file: str | Path | None = None, **overrides: Any) -> ServiceSettings:
    """Build validated settings from the environment, an optional file and overrides.

    Raises:
        ConfigError: an unreadable file, an unknown key or an impossible value.
    """
    from pydantic import ValidationError

    token = _SETTINGS_FILE.set(Path(settings_file) if settings_file else None)
    try:
        return ServiceSettings(**{k: v for k, v in overrides.items() if v is not None})
    except ValidationError as exc:
        problems = "; ".join(_describe(e) for e in exc.errors())
        raise ConfigError(f"invalid service settings: {problems}") from None
    finally:
        _SETTINGS_FILE.reset(token)


def _describe(error: Any) -> str:  # pydantic's ErrorDetails, a TypedDict
    where = ".".join(map(str, error["loc"])) or "settings"
    if where == "admin_key":  # never echo a secret into logs
        return f"{where}: {error['msg']}"
    return f"{where}: {error['msg']} (found {error.get('input')!r})"

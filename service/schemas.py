"""The API's response models (pydantic): what a client gets back, documented in OpenAPI."""

from __future__ import annotations

from pydantic import BaseModel, Field


class Position(BaseModel):
    """A point in the map frame, metres."""

    x: float
    y: float
    z: float


class Orientation(BaseModel):
    """A rotation as a unit quaternion (w, x, y, z) and its yaw in radians (None where unknown)."""

    qw: float | None = None
    qx: float | None = None
    qy: float | None = None
    qz: float | None = None
    yaw: float | None = None


class Submap(BaseModel):
    """One stored submap: where it was taken and from which run."""

    id: int
    run: str
    timestamp: int
    source: str
    position: Position
    orientation: Orientation


class Match(Submap):
    """A retrieved submap with its rank and similarity."""

    rank: int = Field(description="1 for the best match")
    score: float = Field(description="inner product of unit descriptors, in [-1, 1]")
    distance: float = Field(description="Euclidean distance between the descriptors, in [0, 2]")


class Answer(BaseModel):
    """The location the service answers: the best match's pose."""

    submap_id: int
    score: float
    position: Position
    orientation: Orientation


class Timings(BaseModel):
    """Milliseconds per stage of this request."""

    parse: float
    preprocess: float
    queue: float = Field(description="waiting for the encoder's batch to start")
    encode: float = Field(description="the encoder call (shared by every cloud in its batch)")
    search: float
    total: float


class Localization(BaseModel):
    """The answer to one scan."""

    answer: Answer
    matches: list[Match]
    points: int = Field(description="points read from the scan")
    batch_size: int = Field(description="clouds in the encoder call that served this scan")
    timings_ms: Timings
    index_id: str
    weights_digest: str
    request_id: str | None = None


class BatchLocalization(BaseModel):
    """The answers to several scans, in the order they were sent, from one encoder batch."""

    results: list[Localization]
    timings_ms: Timings
    index_id: str
    weights_digest: str
    request_id: str | None = None


class IndexInfo(BaseModel):
    """What the loaded index holds."""

    index_id: str
    count: int
    kind: str
    spec: dict
    weights_digest: str
    built_at: str | None = None
    bbox: dict | list | None = None
    extra: dict = Field(default_factory=dict, description="any further manifest fields")


class Health(BaseModel):
    status: str


class Ready(BaseModel):
    ready: bool
    encoder: bool
    index: bool
    weights_digest: str | None = None
    weights_source: str | None = None
    index_id: str | None = None


class Reloaded(BaseModel):
    """The result of an admin reload."""

    previous_index_id: str
    index_id: str
    count: int


class ErrorDetail(BaseModel):
    code: str
    message: str


class ErrorResponse(BaseModel):
    """The body of every error response."""

    error: ErrorDetail
    request_id: str | None = None

"""The API's response models (pydantic): what a client gets back, documented in OpenAPI."""

from __future__ import annotations

from typing import Literal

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
    source: str = Field(description="the scan's file, relative to the map folder (never a server path)")
    position: Position
    orientation: Orientation


class Check(BaseModel):
    """What registering the query against one candidate found."""

    rank_before: int = Field(description="1-based rank in the descriptor search, before re-ranking; 0: "
                             "not returned by the search (the map's entry nearest the verified pose, "
                             "which verification adds to the verify_k it checks)")
    inliers: int = Field(description="feature correspondences the robust fit kept")
    fitness: float = Field(description="share of the query's points within the fine alignment's reach")
    rmse: float | None = Field(description="RMS distance of those points after alignment, in the "
                               "entry's units (None: the alignment found no such points)")
    confidence: float = Field(description="calibrated probability that this candidate is the place")


class Match(Submap):
    """A retrieved submap with its rank and similarity."""

    rank: int = Field(description="1 for the best match (after re-ranking where verified)")
    score: float = Field(description="inner product of unit descriptors, in [-1, 1]")
    distance: float = Field(description="Euclidean distance between the descriptors, in [0, 2]")
    check: Check | None = Field(default=None, description="registration of this candidate (verified answers)")


class Pose(BaseModel):
    """The query sensor's 6-DoF pose in the map frame."""

    matrix: list[list[float]] = Field(description="4x4 row-major transform, sensor frame to map frame")
    position: Position
    orientation: Orientation


Status = Literal["matched", "ambiguous", "unknown", "unverified"]


class Answer(BaseModel):
    """The location the service answers: the best match, and where verified the scan's own pose.

    ``status``: ``matched`` (the best candidate clears the map's calibrated threshold and no other
    confident candidate is elsewhere), ``ambiguous`` (one is), ``unknown`` (this place is probably
    not in the map; do not act on the match), ``unverified`` (``verify=false``, or the index
    stores no registration clouds: descriptor ranking only, no pose, no confidence).
    """

    submap_id: int
    score: float
    position: Position = Field(description="the matched entry's stored position")
    orientation: Orientation
    status: Status = "unverified"
    confidence: float | None = Field(default=None, description="in [0, 1]; None where unverified")
    pose: Pose | None = Field(default=None, description="the scan's pose in the map (matched or ambiguous "
                              "answers on metric entries only)")
    fitness: float | None = None
    inliers: int | None = None
    scale: Literal["metric", "normalised"] | None = Field(
        default=None, description="normalised: the entry is a benchmark-form submap, registered up to its "
        "stored scale, so no metric pose is given")


class Timings(BaseModel):
    """Milliseconds per stage of this request."""

    parse: float
    preprocess: float
    queue: float = Field(description="waiting for the encoder's batch to start")
    encode: float = Field(description="the encoder call (shared by every cloud in its batch)")
    search: float
    verify_features: float = Field(0.0, description="the query's registration features, computed "
                                   "beside the encoder (0 where unverified)")
    verify: float = Field(0.0, description="registering the top candidates after the search "
                          "(0 where unverified)")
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
    runs: dict[str, int] = Field(default_factory=dict, description="submaps per run")
    calibrated: bool = Field(False, description="the map's confidences come from a fit on its own "
                             "revisits (`rpr-index calibrate`); false: the uncalibrated default")
    calibration_current: bool | None = Field(None, description="the fit was made on the map as it "
                                             "is now (false: before an add or remove; null: not "
                                             "calibrated, or fit before this was recorded)")


class Health(BaseModel):
    status: str


class Ready(BaseModel):
    ready: bool
    encoder: bool
    index: bool
    weights_digest: str | None = None
    weights_source: str | None = Field(None, description="`seeded-init:SEED`, or `sha256:DIGEST` for "
                                       "a checkpoint (named by its digest, never by its path)")
    index_id: str | None = None
    replica: str | None = Field(None, description="which replica answered (`i/N`) under `rpr-serve --replicas`")
    index_on_disk: str | None = Field(None, description="the index id in the watched index folder; "
                                      "differs from index_id while a reload is pending or if it failed")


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

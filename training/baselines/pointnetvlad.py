"""PointNetVLAD (Uy and Lee, CVPR 2018): PointNet features pooled by NetVLAD, the classic peer.

It is not rotation invariant: its point-wise MLP sees raw coordinates, and the input T-Net
(PointNet's learned 3 x 3 alignment) is a soft correction, not an invariance. That is what
the rotated settings are to show.

Sized for a 2-core CPU: the original's per-point widths (64, 64, 64, 128, 1024) and 64
clusters become (64, 64, 128, 256) and 16 clusters, and the 64 x 64 feature transform is
left out; the design (T-Net, shared MLP, NetVLAD with context gating, 256-d output) is the
original's. The output is L2-normalised so it obeys ``model.spec.DESCRIPTOR_SPEC``.
"""

from __future__ import annotations

import hashlib
import io
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from model.errors import CheckpointError


@dataclass(frozen=True)
class PointNetVLADConfig:
    """Hyper-parameters; they travel in the checkpoint with the weights."""

    widths: tuple[int, ...] = (64, 64, 128, 256)  # shared per-point MLP
    clusters: int = 16
    output_dim: int = 256
    input_transform: bool = True  # PointNet's 3 x 3 T-Net
    gating: bool = True  # context gating after the NetVLAD projection

    def to_dict(self) -> dict:
        d = asdict(self)
        d["widths"] = list(self.widths)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> PointNetVLADConfig:
        known = {k: d[k] for k in ("widths", "clusters", "output_dim", "input_transform",
                                   "gating") if k in d}
        if "widths" in known:
            known["widths"] = tuple(known["widths"])
        return cls(**known)


def _mlp(widths: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(widths[:-1], widths[1:], strict=True):
        layers += [nn.Conv1d(a, b, 1, bias=False), nn.BatchNorm1d(b), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class TNet(nn.Module):
    """Predicts a 3 x 3 matrix from the cloud, initialised to the identity."""

    def __init__(self):
        super().__init__()
        self.features = _mlp([3, 64, 128, 256])
        self.head = nn.Sequential(nn.Linear(256, 128), nn.ReLU(inplace=True), nn.Linear(128, 9))
        nn.init.zeros_(self.head[-1].weight)
        with torch.no_grad():
            self.head[-1].bias.copy_(torch.eye(3).flatten())

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # x: (B, 3, N)
        return self.head(self.features(x).amax(dim=2)).view(-1, 3, 3)


class NetVLAD(nn.Module):
    """Soft-assignment VLAD pooling of (B, C, N) features into (B, output_dim), with gating."""

    def __init__(self, dim: int, clusters: int, output_dim: int, gating: bool):
        super().__init__()
        self.assign = nn.Conv1d(dim, clusters, 1, bias=False)
        self.assign_bn = nn.BatchNorm1d(clusters)
        self.centroids = nn.Parameter(torch.randn(clusters, dim) / dim**0.5)
        self.project = nn.Linear(dim * clusters, output_dim, bias=False)
        self.project_bn = nn.BatchNorm1d(output_dim)
        self.gate = nn.Linear(output_dim, output_dim) if gating else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a = F.softmax(self.assign_bn(self.assign(x)), dim=1)  # (B, K, N)
        vlad = torch.einsum("bkn,bcn->bkc", a, x) - a.sum(dim=2, keepdim=True) * self.centroids
        vlad = F.normalize(vlad, dim=2)  # intra-normalisation per cluster
        vlad = F.normalize(vlad.flatten(1), dim=1)
        out = self.project_bn(self.project(vlad))
        if self.gate is not None:
            out = out * torch.sigmoid(self.gate(out))
        return out


class PointNetVLAD(nn.Module):
    """``forward(points (B, N, 3)) -> (B, output_dim)`` unit-norm descriptors."""

    def __init__(self, config: PointNetVLADConfig = PointNetVLADConfig()):
        super().__init__()
        self.config = config
        self.tnet = TNet() if config.input_transform else None
        self.features = _mlp([3, *config.widths])
        self.pool = NetVLAD(config.widths[-1], config.clusters, config.output_dim, config.gating)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        x = points.transpose(1, 2)  # (B, 3, N)
        if self.tnet is not None:
            x = torch.bmm(self.tnet(x), x)
        return F.normalize(self.pool(self.features(x)), dim=1)


def save_pointnetvlad(model: PointNetVLAD, path: str | Path, **extra) -> None:
    """Save config and weights (tensors only, loadable with ``weights_only=True``)."""
    torch.save({"model": "pointnetvlad", "config": model.config.to_dict(),
                "state_dict": model.state_dict(), **extra}, path)


def load_pointnetvlad(path: str | Path | None = None, seed: int = 0) -> PointNetVLAD:
    """The baseline from a checkpoint of :func:`save_pointnetvlad`, or seeded init for None.

    A checkpoint may also be a dict with ``model_state`` / ``state_dict`` and ``config``
    (a training loop's own format), or a bare state dict.

    Raises:
        CheckpointError: the file is missing, unreadable, or its weights do not fit.
    """
    if path is None:
        torch.manual_seed(seed)
        return PointNetVLAD().eval()
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"expected a PointNetVLAD checkpoint at {path}, found no file")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for corrupt or unsafe files
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({exc})") from None
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path}: expected a dict checkpoint, found {type(ckpt).__name__}")
    state = ckpt.get("state_dict", ckpt.get("model_state", ckpt))
    config = PointNetVLADConfig.from_dict(ckpt.get("config", {}) or {})
    model = PointNetVLAD(config)
    try:
        model.load_state_dict(state)
    except (RuntimeError, TypeError) as exc:
        raise CheckpointError(f"{path}: weights do not fit PointNetVLAD{config} ({exc})") from None
    return model.eval()


def weights_digest(model: nn.Module) -> str:
    """SHA-256 over the state dict's tensors, in key order."""
    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        buf = io.BytesIO()
        np.save(buf, v.detach().cpu().numpy(), allow_pickle=False)
        h.update(buf.getvalue())
    return h.hexdigest()


class PointNetVLADEmbedder:
    """``embed(clouds (n, N, 3) float64) -> (n, 256) float32`` for the evaluator."""

    def __init__(self, model: PointNetVLAD):
        self.model = model.eval()

    def __call__(self, clouds: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(np.asarray(clouds), dtype=torch.float32)
        with torch.no_grad():
            return self.model(x).numpy().astype(np.float32)

"""RPR-Net: a dense stack of ARIConv blocks over shared seeds, GeM pooling, a 256-d descriptor.

Layout (the paper's figure, made concrete):

    RIFs(seed -> cloud neighbours) ──> stem ARIConv (input features: those RIFs) ──> x0 (64)
    RIFs(seed -> seed neighbours), shared by blocks 1-5
    block j = 1..4: input x0 + x1 + ... + x_{j-1} (element-wise sum), 64 -> 64
    block 5: input concat(x1, x2, x3, x4) (256) through a shared linear transition to 64
             (as DenseNet-BC does: gathering 256 channels for 32 neighbours of every seed
             moved 134 MB per cloud and took half the encoder's time), convolution 64 -> 64,
             shared MLP to 256
    GeM over the seeds (or NetVLAD for the ablation), L2 normalisation

Six ARIConvs in all, as the paper counts them. ``dense=False`` (the ablation) chains the
blocks instead: block j takes x_{j-1}, block 5 takes x4 alone.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from model.ariconv import ARIConv, GatherContraction
from model.errors import ConfigError
from model.features import FAMILY_SIZES, feature_count, rotation_invariant_features
from model.geometry import Neighbourhoods, neighbourhoods


@dataclass(frozen=True)
class NetworkConfig:
    """Hyper-parameters of RPR-Net; they travel with the weights in every checkpoint."""

    n_points: int = 4096
    n_seeds: int = 1024
    k: int = 32
    channels: int = 64
    out_dim: int = 256
    hidden: int = 16
    rif_hidden: int = 32
    attention_reduction: int = 16
    families: tuple[str, ...] = field(default=("spherical", "individual", "group"))
    attention: bool = True
    dense: bool = True
    pooling: str = "gem"  # "gem" or "netvlad"
    netvlad_clusters: int = 8
    gem_p: float = 3.0

    def __post_init__(self):
        object.__setattr__(self, "families", tuple(self.families))
        for fam in self.families:
            if fam not in FAMILY_SIZES:
                raise ConfigError(f"network.families: unknown family {fam!r}; expected some of {list(FAMILY_SIZES)}")
        if not self.families:
            raise ConfigError("network.families: at least one RIF family is needed")
        if self.pooling not in ("gem", "netvlad"):
            raise ConfigError(f"network.pooling: expected 'gem' or 'netvlad', found {self.pooling!r}")
        if not 1 <= self.k <= self.n_seeds <= self.n_points:
            raise ConfigError(f"network: need 1 <= k <= n_seeds <= n_points, found k={self.k}, "
                              f"n_seeds={self.n_seeds}, n_points={self.n_points}")
        for name in ("channels", "out_dim", "hidden", "rif_hidden", "attention_reduction", "netvlad_clusters"):
            if getattr(self, name) < 1:
                raise ConfigError(f"network.{name}: must be a positive integer, found {getattr(self, name)}")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["families"] = list(self.families)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> NetworkConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"network: unknown keys {unknown}; known keys are {sorted(known)}")
        return cls(**d)


class GeM(nn.Module):
    """Generalised-mean pooling over points with a learnable exponent p (rotation-invariant)."""

    def __init__(self, p: float = 3.0, eps: float = 1e-6):
        super().__init__()
        self.p = nn.Parameter(torch.tensor(float(p)))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, N, C) -> (B, C)
        p = self.p.clamp(min=1.0)
        return x.clamp(min=self.eps).pow(p).mean(dim=1).pow(1.0 / p)

    def forward_train(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`forward` with a cheaper backward (the training fast path): equal up to rounding.

        ``pow`` with a tensor exponent is a slow scalar loop on the CPU, and its autograd
        backward runs two more (``p x^(p-1)`` and ``x^p log x``) plus masks: ~100 ms of a
        batch-8 step. :class:`_GeMFunction` computes ``x^p`` as ``exp(p log x)`` and reuses
        ``log x`` and ``x^p`` in its hand-written backward (36 ms, measured).
        """
        return _GeMFunction.apply(x, self.p.clamp(min=1.0), self.eps)


class _GeMFunction(torch.autograd.Function):
    """``x.clamp(min=eps).pow(p).mean(dim=1).pow(1 / p)`` for x (B, N, C) and a scalar p,
    with its gradients for x and p (tests/model/test_train_fast_path.py holds them equal to
    autograd's on the plain form)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, p: torch.Tensor, eps: float):  # type: ignore[override]
        kept = x >= eps  # clamp passes the gradient where x >= eps, as torch.clamp's backward does
        log_x = x.clamp(min=eps).log_()
        x_p = torch.exp(log_x * p)
        m = x_p.mean(dim=1)
        out = m.pow(1.0 / p)
        ctx.save_for_backward(kept, log_x, x_p, m, out, p)
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor):  # type: ignore[override]
        kept, log_x, x_p, m, out, p = ctx.saved_tensors
        n = x_p.shape[1]
        # out = m^(1/p): d out / d m = out / (p m); m = mean_n x^p: d m / d x = p x^(p-1) / n
        grad_m = grad * out / (p * m)
        grad_x = torch.exp(log_x * (p - 1)).mul_((grad_m * (p / n)).unsqueeze(1)).mul_(kept)
        # d out / d p = out (d log m / d p / p - log m / p^2), d log m / d p = mean_n(x^p log x) / m
        grad_p = (grad * out * ((x_p * log_x).mean(dim=1) / (p * m) - m.log() / (p * p))).sum()
        return grad_x, grad_p, None


class NetVLAD(nn.Module):
    """NetVLAD aggregation (soft-assigned residuals to learned centres), then a linear map to out_dim."""

    def __init__(self, channels: int, clusters: int, out_dim: int):
        super().__init__()
        self.assign = nn.Linear(channels, clusters)
        self.centres = nn.Parameter(torch.randn(clusters, channels) / channels**0.5)
        self.project = nn.Linear(clusters * channels, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, N, C) -> (B, out_dim)
        soft = torch.softmax(self.assign(x), dim=-1)  # (B, N, Kc)
        vlad = torch.einsum("bnk,bnc->bkc", soft, x) - soft.sum(1).unsqueeze(-1) * self.centres
        vlad = F.normalize(vlad, dim=-1).flatten(1)
        return self.project(F.normalize(vlad, dim=-1))


def gather_neighbours(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """values (B, M, C), index (B, Ns, K) -> (B, Ns, K, C)."""
    b, m, c = values.shape
    _, n, k = index.shape
    # index_select on the flattened batch is ~2x faster on CPU than torch.gather with an expanded index
    offsets = torch.arange(b, device=index.device).view(b, 1, 1) * m
    return values.reshape(b * m, c).index_select(0, (index + offsets).reshape(-1)).reshape(b, n, k, c)


@dataclass
class GeometryBatch:
    """Neighbourhood indices of a batch of clouds, stacked as tensors."""

    seeds: torch.Tensor  # (B, Ns)
    to_cloud: torch.Tensor  # (B, Ns, K)
    to_seeds: torch.Tensor  # (B, Ns, K)

    @classmethod
    def stack(cls, items: list[Neighbourhoods]) -> GeometryBatch:
        return cls(*(torch.from_numpy(np.stack([getattr(g, f) for g in items]))
                     for f in ("seeds", "to_cloud", "to_seeds")))


class RPRNet(nn.Module):
    """The RPR-Net encoder: a prepared cloud (and its neighbourhoods) in, a unit descriptor out.

    Given a ``gather_contract`` (the trainer sets ``training.gather_contract.gather_contract``),
    with gradients enabled on the CPU the blocks run :meth:`ARIConv.forward_indexed` and GeM
    :meth:`GeM.forward_train`, which compute the same function with a backward pass about twice
    as cheap; without gradients (inference, validation), or without one (None, the default),
    they run :meth:`ARIConv.forward` and :meth:`GeM.forward`, unchanged.
    """

    gather_contract: GatherContraction | None = None

    def __init__(self, config: NetworkConfig | None = None):
        super().__init__()
        self.config = cfg = config or NetworkConfig()
        n_rif = feature_count(cfg.families)
        common = dict(hidden=cfg.hidden, rif_hidden=cfg.rif_hidden, attention=cfg.attention,
                      attention_reduction=cfg.attention_reduction)
        self.stem = ARIConv(n_rif, n_rif, cfg.channels, **common)
        self.blocks = nn.ModuleList([ARIConv(n_rif, cfg.channels, cfg.channels, **common) for _ in range(4)])
        self.transition = (
            nn.Sequential(nn.Linear(4 * cfg.channels, cfg.channels), nn.LayerNorm(cfg.channels), nn.ReLU())
            if cfg.dense else nn.Identity()
        )
        self.head = ARIConv(n_rif, cfg.channels, cfg.channels, post_channels=cfg.out_dim, **common)
        self.pool = (GeM(cfg.gem_p) if cfg.pooling == "gem"
                     else NetVLAD(cfg.out_dim, cfg.netvlad_clusters, cfg.out_dim))

    def geometry(self, clouds: np.ndarray) -> GeometryBatch:
        """Seeds and neighbourhoods of (B, N, 3) clouds (numpy, float64)."""
        cfg = self.config
        return GeometryBatch.stack([neighbourhoods(c, cfg.n_seeds, cfg.k) for c in clouds])

    def forward(self, points: torch.Tensor, geometry: GeometryBatch | None = None,
                reference: bool = False, timings: dict | None = None) -> torch.Tensor:
        """Descriptors of a batch of clouds.

        Args:
            points: (B, N, 3) prepared clouds.
            geometry: their neighbourhoods; computed here when omitted.
            reference: use the materialised-kernel ARIConv (tests only: ~1000x the memory).
            timings: when given, filled with seconds per stage (for profiling).

        Returns:
            (B, out_dim) float32, unit L2 norm.
        """
        clock = _Clock(timings)
        if geometry is None:
            geometry = self.geometry(points.detach().cpu().double().numpy())
            clock("neighbours")
        # float32 from here: the discrete choices (seeds, neighbours) were made in float64, and
        # float32 features keep descriptors invariant to ~1e-6 at half the cost
        pts = points.float()
        seeds_xyz = gather_neighbours(pts, geometry.seeds.unsqueeze(-1)).squeeze(2)
        rif_cloud = rotation_invariant_features(seeds_xyz, gather_neighbours(pts, geometry.to_cloud),
                                                self.config.families)
        rif_seeds = rotation_invariant_features(seeds_xyz, gather_neighbours(seeds_xyz, geometry.to_seeds),
                                                self.config.families)
        clock("features")
        # the training fast path: a compiled contraction, gradients on, on the CPU
        contract = (self.gather_contract if not reference and torch.is_grad_enabled() and pts.device.type == "cpu"
                    else None)
        if contract is not None:
            def conv(layer: ARIConv, rifs: torch.Tensor, inp: torch.Tensor) -> torch.Tensor:
                # same function, cheaper backward (ARIConv.forward_indexed)
                return layer.forward_indexed(rifs, inp, geometry.to_seeds, contract)

            x0 = self.stem.forward_train(rif_cloud, rif_cloud)
        else:
            def conv(layer: ARIConv, rifs: torch.Tensor, inp: torch.Tensor) -> torch.Tensor:
                feats = gather_neighbours(inp, geometry.to_seeds)
                return layer.forward_reference(rifs, feats) if reference else layer(rifs, feats)

            x0 = (self.stem.forward_reference if reference else self.stem)(rif_cloud, rif_cloud)
        clock("stem")
        outputs = [x0]
        for j, block in enumerate(self.blocks):
            inp = torch.stack(outputs).sum(0) if self.config.dense else outputs[-1]
            outputs.append(conv(block, rif_seeds, inp))
            clock(f"block{j + 1}")
        last = self.transition(torch.cat(outputs[1:], dim=-1)) if self.config.dense else outputs[-1]
        x = conv(self.head, rif_seeds, last)
        clock("block5")
        pooled = self.pool.forward_train(x) if contract is not None and isinstance(self.pool, GeM) else self.pool(x)
        out = F.normalize(pooled, dim=-1)
        clock("pooling")
        return out


class _Clock:
    """Accumulates wall time per stage into a dict, or does nothing."""

    def __init__(self, sink: dict | None):
        self.sink = sink
        self.last = time.perf_counter()

    def __call__(self, stage: str) -> None:
        if self.sink is None:
            return
        now = time.perf_counter()
        self.sink[stage] = self.sink.get(stage, 0.0) + now - self.last
        self.last = now


def parameter_count(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)

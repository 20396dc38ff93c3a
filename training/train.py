"""Training RPR-Net with the paper's recipe.

Triplet margin loss on descriptor distances with batch-hard mining inside batches built from
positive pairs; dynamic batch sizing (start at 16, grow by 40% after an epoch whose share of
active triplets fell below 70%, up to 96); RAdam with a step learning-rate schedule; random
jitter, translation, point removal and erasing. :class:`Trainer` holds a run (step, epoch,
checkpoints); :func:`train` is the one-call form. Checkpoints carry optimizer, schedule, batch
size, random state and the step within the epoch, so ``--resume`` continues at the next step
where a run stopped (Ctrl-C and SIGTERM stop after the step in progress and save first).
The same entry point runs under ``torchrun`` with DistributedDataParallel (gloo on CPU,
NCCL on GPUs): each process trains on its share of every batch's pairs, and all processes
agree after each step whether to stop (rank 0's clock decides the wall-clock budget).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import hashlib
import json
import logging
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from datasets.errors import DatasetError
from model.encoder import Encoder, load_checkpoint, save_checkpoint, state_digest
from model.errors import ConfigError
from model.network import NetworkConfig, RPRNet
from training.scanset import ScanSet, ScanTrainingSet, scan_recall

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class DataConfig:
    dir: str = ""  # a dataset folder with training sets (`rpr-data sets DIR` writes DIR/sets/)
    sets: str = "training"  # which set file: training (ours), training_baseline or training_refined
    val_dir: str = ""  # held-out dataset for validation recall; empty: data.dir's test sets
    kind: str = "submaps"  # "submaps" (benchmark sets) or "scans" (a scan set: `rpr-train scanset`)
    pos_radius: float = 3.0  # scans: positives within this many metres, at any heading
    neg_radius: float = 20.0  # scans: negatives beyond this


@dataclass(frozen=True)
class AugmentConfig:
    jitter_sigma: float = 0.001
    jitter_clip: float = 0.002
    translation: float = 0.01
    removal_max: float = 0.1  # up to this share of points dropped (replaced by repeats)
    erase_probability: float = 0.5
    erase_scale: tuple[float, float] = (0.02, 0.2)  # share of the cloud's extent erased
    yaw: bool = False  # random rotation about z: the non-invariant baseline needs it, RPR-Net does not


@dataclass(frozen=True)
class OptimConfig:
    epochs: int = 40
    lr: float = 1e-3
    weight_decay: float = 1e-4
    lr_milestones: tuple[int, ...] = (30,)
    lr_gamma: float = 0.1
    margin: float = 0.2
    batch_size: int = 16
    batch_size_max: int = 96
    batch_expansion: float = 1.4
    active_threshold: float = 0.7
    batches_per_epoch: int = 0  # 0: one pass over the training submaps
    val_every: int = 5
    seed: int = 0
    workers: int = 0
    max_wall_minutes: float = 0.0  # stop (with a checkpoint) once training has run this long; 0: no limit
    init_weights: str = ""  # start from these weights (fine-tuning) instead of a seeded initialisation
    threads: int = 0  # torch intra-op threads (0: torch's default); 1 is faster on a shared machine


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run needs; written into every checkpoint's meta."""

    out_dir: str = "runs/rprnet"
    model: str = "rprnet"  # or "pointnetvlad": the non-invariant baseline, trained the same way
    data: DataConfig = field(default_factory=DataConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["network"] = self.network.to_dict()
        return d


_SECTIONS = {"data": DataConfig, "augment": AugmentConfig, "optim": OptimConfig}


def config_from_dict(raw: dict) -> TrainConfig:
    """Validate a nested dict (from YAML) into a TrainConfig; unknown keys are named."""
    if not isinstance(raw, dict):
        raise ConfigError(f"a training config must be a mapping, found {type(raw).__name__}")
    top = {"out_dir", "model", "network", *_SECTIONS}
    unknown = sorted(set(raw) - top)
    if unknown:
        raise ConfigError(f"unknown top-level keys {unknown}; expected some of {sorted(top)}")
    kwargs: dict = {}
    if "out_dir" in raw:
        kwargs["out_dir"] = str(raw["out_dir"])
    if "model" in raw:
        if raw["model"] not in ("rprnet", "pointnetvlad"):
            raise ConfigError(f"model: expected 'rprnet' or 'pointnetvlad', found {raw['model']!r}")
        kwargs["model"] = raw["model"]
    for name, cls in _SECTIONS.items():
        section = raw.get(name) or {}
        known = {f.name: f for f in dataclasses.fields(cls)}
        bad = sorted(set(section) - set(known))
        if bad:
            raise ConfigError(f"{name}: unknown keys {bad}; known keys are {sorted(known)}")
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in section.items()}
        kwargs[name] = cls(**values)
    kwargs["network"] = NetworkConfig.from_dict(raw.get("network") or {})
    cfg = TrainConfig(**kwargs)
    _check_values(cfg)
    return cfg


def _check_values(cfg: TrainConfig) -> None:
    o, d, a = cfg.optim, cfg.data, cfg.augment
    rules = [
        (o.epochs >= 1, "optim.epochs", "at least 1", o.epochs),
        (o.lr > 0, "optim.lr", "positive", o.lr),
        (o.margin > 0, "optim.margin", "positive", o.margin),
        (2 <= o.batch_size <= o.batch_size_max, "optim.batch_size", "between 2 and batch_size_max",
         o.batch_size),
        (o.batch_expansion >= 1, "optim.batch_expansion", ">= 1", o.batch_expansion),
        (0 <= o.active_threshold <= 1, "optim.active_threshold", "in [0, 1]", o.active_threshold),
        (0 < o.lr_gamma <= 1, "optim.lr_gamma", "in (0, 1]", o.lr_gamma),
        (o.val_every >= 0, "optim.val_every", ">= 0", o.val_every),
        (o.workers >= 0, "optim.workers", ">= 0", o.workers),
        (o.threads >= 0, "optim.threads", ">= 0", o.threads),
        (d.kind in ("submaps", "scans"), "data.kind", "'submaps' or 'scans'", d.kind),
        (0 < d.pos_radius < d.neg_radius, "data.pos_radius", "positive and below data.neg_radius", d.pos_radius),
        (0 <= a.removal_max < 1, "augment.removal_max", "in [0, 1)", a.removal_max),
        (0 <= a.erase_probability <= 1, "augment.erase_probability", "in [0, 1]", a.erase_probability),
    ]
    for ok, key, expected, found in rules:
        if not ok:
            raise ConfigError(f"{key}: expected {expected}, found {found!r}")
    if not d.dir:
        raise ConfigError("data.dir: a dataset folder is required")
    if o.init_weights and not Path(o.init_weights).is_file():
        raise ConfigError(f"optim.init_weights: {o.init_weights} is not a file")


def load_config(path: str | Path, overrides: dict | None = None) -> TrainConfig:
    """Read a YAML config; ``overrides`` (``{"optim.epochs": 2}``) replace single keys."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such config file")
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from None
    for dotted, value in (overrides or {}).items():
        node = raw
        *parents, leaf = dotted.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return config_from_dict(raw)


# --------------------------------------------------------------------------- data


@dataclass
class TrainingSet:
    """Training submaps with their positives (within r_pos) and non-negatives (within r_neg)."""

    paths: list[Path]
    xy: np.ndarray
    positives: list[np.ndarray]
    non_negatives: list[np.ndarray]

    @classmethod
    def from_tuples(cls, content: dict, root: Path) -> TrainingSet:
        """From a training-set file written by ``rpr-data sets`` (``datasets.sets``)."""
        tuples = content["tuples"]
        return cls([root / t["file"] for t in tuples],
                   np.array([[t["northing"], t["easting"]] for t in tuples]).reshape(-1, 2),
                   [np.asarray(t["positives"], dtype=np.int64) for t in tuples],
                   [np.asarray(t["non_negatives"], dtype=np.int64) for t in tuples])

    def __len__(self) -> int:
        return len(self.paths)


def training_set(cfg: DataConfig) -> TrainingSet | ScanTrainingSet:
    """The training tuples of ``cfg.dir``: benchmark submaps (positives within 10 m, negatives
    beyond 50 m, from ``rpr-data sets``) or, with ``kind: scans``, a scan set's scans (positives
    within ``pos_radius``, negatives beyond ``neg_radius``).

    Raises:
        ConfigError: the folder or its training sets are missing (named with the fix).
        DatasetError: the sets hold too few usable tuples.
    """
    from datasets.sets import read_sets

    root = Path(cfg.dir)
    if not root.is_dir():
        raise ConfigError(f"data.dir: {root} is not a folder")
    if cfg.kind == "scans":
        return ScanTrainingSet.open(root, cfg.pos_radius, cfg.neg_radius)
    path = root / "sets" / f"{cfg.sets}.json"
    if not path.is_file():
        raise ConfigError(f"data.dir: {root} has no training sets ({path} is missing); "
                          f"make them with `rpr-data sets {root}`")
    ts = TrainingSet.from_tuples(read_sets(path), root)
    usable = sum(len(p) > 0 for p in ts.positives)
    if usable < 2:
        raise DatasetError(f"{path}: {usable} training submaps have a positive; expected at least 2")
    return ts


def augment(cloud: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """Jitter, translate, drop points and erase a box; always returns the same number of points.

    Dropped and erased points are replaced by repeats of kept ones, since the network takes a
    fixed count. No rotation: the network is invariant to it by construction.
    """
    n = len(cloud)
    out = cloud + np.clip(rng.normal(0, cfg.jitter_sigma, cloud.shape), -cfg.jitter_clip, cfg.jitter_clip)
    out = out + rng.uniform(-cfg.translation, cfg.translation, size=(1, 3))
    keep = np.ones(n, dtype=bool)
    if cfg.removal_max > 0:
        keep[rng.choice(n, int(rng.uniform(0, cfg.removal_max) * n), replace=False)] = False
    if rng.random() < cfg.erase_probability:
        lo, hi = out.min(0), out.max(0)
        size = (hi - lo) * np.sqrt(rng.uniform(*cfg.erase_scale))
        corner = lo + rng.random(3) * (hi - lo - size)
        keep &= ~np.all((out >= corner) & (out <= corner + size), axis=1)
    if cfg.yaw:
        a = rng.uniform(-np.pi, np.pi)
        c, s_ = np.cos(a), np.sin(a)
        out = out @ np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]]).T
    if keep.sum() < n // 2:  # never erase most of a cloud
        keep[:] = True
    kept = np.flatnonzero(keep)
    idx = np.concatenate([kept, rng.choice(kept, n - len(kept))]) if len(kept) < n else kept
    return out[idx]


def pair_batches(ts: TrainingSet, batch_size: int, n_batches: int, rng: np.random.Generator) -> list[list[int]]:
    """Batches of ``batch_size // 2`` (anchor, positive) pairs; anchors are not each other's negatives."""
    anchors = np.flatnonzero([len(p) > 0 for p in ts.positives])
    order = rng.permutation(anchors)
    batches, cursor = [], 0
    pairs = batch_size // 2
    for _ in range(n_batches):
        batch: list[int] = []
        while len(batch) < 2 * pairs:
            if cursor >= len(order):
                order, cursor = rng.permutation(anchors), 0
            a = int(order[cursor])
            cursor += 1
            if a in batch:
                continue
            p = int(rng.choice(ts.positives[a]))
            batch += [a, p]
        batches.append(batch)
    return batches


def batch_masks(ts: TrainingSet | ScanTrainingSet, batch: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, B) boolean masks of positives and negatives among a batch's members."""
    b = len(batch)
    pos = torch.zeros(b, b, dtype=torch.bool)
    non_neg = torch.zeros(b, b, dtype=torch.bool)
    for i, a in enumerate(batch):
        pos[i] = torch.from_numpy(np.isin(batch, ts.positives[a]))
        non_neg[i] = torch.from_numpy(np.isin(batch, ts.non_negatives[a]))
    idx = torch.arange(b)
    pos[idx, idx] = False
    same = torch.tensor(batch)[:, None] == torch.tensor(batch)[None, :]
    return pos & ~same, ~non_neg & ~same


# --------------------------------------------------------------------------- loss and schedule


def batch_hard_triplet_loss(descriptors: torch.Tensor, positives: torch.Tensor, negatives: torch.Tensor,
                            margin: float) -> tuple[torch.Tensor, dict]:
    """Triplet loss of each anchor with its hardest positive and hardest negative in the batch.

    Returns the mean loss over anchors with both a positive and a negative, and stats:
    ``triplets`` (that count) and ``active`` (how many gave a non-zero loss).
    """
    dist_ = torch.cdist(descriptors, descriptors)
    big = dist_.detach().max() + 1.0
    hardest_pos = torch.where(positives, dist_, torch.zeros_like(dist_)).max(dim=1).values
    hardest_neg = torch.where(negatives, dist_, big.expand_as(dist_)).min(dim=1).values
    valid = positives.any(1) & negatives.any(1)
    losses = torch.relu(hardest_pos - hardest_neg + margin)[valid]
    stats = {"triplets": int(valid.sum()), "active": int((losses > 0).sum()),
             "hardest_pos": hardest_pos[valid].detach(), "hardest_neg": hardest_neg[valid].detach()}
    loss = losses.mean() if len(losses) else descriptors.sum() * 0.0
    return loss, stats


def next_batch_size(current: int, active_share: float, cfg: OptimConfig) -> int:
    """The dynamic batch size after an epoch (MinkLoc3D's rule, as RPR-Net uses it)."""
    if active_share < cfg.active_threshold:
        return min(cfg.batch_size_max, max(current + 1, int(current * cfg.batch_expansion)))
    return current


# --------------------------------------------------------------------------- the loop


class _Distributed:
    """Rank and world size, from torchrun's environment; a no-op outside it.

    A process group that is already initialised (by a caller) is used and left open; one made
    here is closed by :meth:`close`.
    """

    def __init__(self):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.enabled = self.world > 1
        self.owned = False
        if self.enabled and not dist.is_initialized():
            backend = "nccl" if torch.cuda.is_available() else "gloo"
            dist.init_process_group(backend)
            self.owned = True
        nccl = self.enabled and dist.get_backend() == "nccl"
        self.device = torch.device("cuda", torch.cuda.current_device()) if nccl else torch.device("cpu")

    def sum(self, values: list[float]) -> list[float]:
        if not self.enabled:
            return values
        t = torch.tensor(values, dtype=torch.float64, device=self.device)
        dist.all_reduce(t)
        return t.tolist()

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()

    def close(self) -> None:
        if self.enabled and self.owned and dist.is_initialized():
            dist.destroy_process_group()


def _load_clouds(paths: list[Path]) -> np.ndarray:
    from datasets.layout import load_submap

    return np.stack([load_submap(p) for p in paths])


def validate(model: torch.nn.Module, val_dir: str | Path, settings: tuple[str, ...] | None = None) -> dict:
    """Average recall of the current weights on a dataset's test sets, per rotation setting.

    By default RPR-Net is validated unrotated only (its invariance makes SO(3) the same figure
    at twice the cost), the baseline unrotated and under SO(3).
    """
    if settings is None:
        settings = ("none",) if isinstance(model, RPRNet) else ("none", "so3")
    from training.baselines.pointnetvlad import PointNetVLADEmbedder
    from training.evaluate import Method, evaluate_method, load_eval_runs

    all_sets = load_eval_runs(val_dir)
    runs = all_sets.get("test") or all_sets.get("test_oxford") or next(iter(all_sets.values()))
    embed = Encoder(model, source="training").encode if isinstance(model, RPRNet) else PointNetVLADEmbedder(model)
    out = {}
    for s in settings:
        recall, _ = evaluate_method(Method("validation", embed), runs, s)
        out[s] = {"recall_at_1": recall.recall_at_1, "recall_at_1pct": recall.recall_one_percent}
    model.train()
    return out


def validate_scans(model: torch.nn.Module, val_dir: str | Path) -> dict:
    """Revisit recall@1 within 5 m on a held-out scan set, as taken (``none``) and rotated with
    gravity unknown (``so3``, where the set has that variant); ``score`` is their mean."""
    scans = ScanSet.open(val_dir)  # opened once for both settings
    out: dict = {"none": scan_recall(model, scans, variant=0)}
    if scans.variants > 1:
        out["so3"] = scan_recall(model, scans, variant=1)
    out["score"] = float(np.mean([v["recall_at_1"] for v in out.values()]))
    return out


def build_model(cfg: TrainConfig) -> torch.nn.Module:
    """The network ``cfg.model`` names, initialised from torch's current random state."""
    if cfg.model == "rprnet":
        from training.gather_contract import gather_contract

        net = RPRNet(cfg.network)
        net.gather_contract = gather_contract  # the training path's compiled contraction (CPU)
        return net
    from training.baselines.pointnetvlad import PointNetVLAD

    return PointNetVLAD()


def _zero_totals() -> dict:
    return {"loss": 0.0, "triplets": 0, "active": 0, "clouds": 0, "steps": 0}


def _batches_digest(batches: list[list[int]]) -> str:
    return hashlib.sha256(json.dumps(batches).encode()).hexdigest()[:16]


# why a run stopped before its last epoch; the summary's ``stop``
STOP_MAX_STEPS, STOP_BUDGET, STOP_INTERRUPTED = "max_steps", "budget", "interrupted"


class Trainer:
    """One training run: its network, optimizer, schedule, data and position.

    The position (``state``) is the number of finished epochs (``epoch``), optimizer steps in
    all (``step``) and steps done within the current epoch (``epoch_step``), with that epoch's
    running sums (``epoch_totals``), its batch size and the wall-clock time trained. An epoch's
    batch order is a function of ``(optim.seed, epoch, batch_size)`` and a step's augmentation
    draws one of ``(optim.seed, epoch, epoch_step, rank)``, so a checkpoint taken anywhere, also
    mid-epoch, resumes at the next step and trains the same batches, with the same
    augmentation, as an uninterrupted run would have.

    Stops (``max_steps``, the wall-clock budget, SIGINT/SIGTERM) are agreed by all processes of
    a DistributedDataParallel run after every step: one ``all_reduce`` carries the step's
    sums, every process's "a signal came" flag and rank 0's "the budget is spent" flag (only
    rank 0's clock counts), so all ranks stop after the same step. A first Ctrl-C or SIGTERM
    stops after the step in progress (with a checkpoint); a second one interrupts at once and
    saves what there is.

    Typical use::

        trainer = Trainer.from_config(cfg)
        trainer.resume()                 # out_dir/last.pt, if there is one
        summary = trainer.fit()
        trainer.close()

    Args:
        clock: seconds, for the wall-clock budget (``optim.max_wall_minutes``); tests pass a
            fake one.
    """

    def __init__(self, cfg: TrainConfig, model: torch.nn.Module, ts: TrainingSet | ScanTrainingSet, *,
                 ddp: _Distributed | None = None, progress: bool = False,
                 clock: Callable[[], float] = time.perf_counter):
        self.cfg = cfg
        self.model = model
        self.ts = ts
        self.ddp = ddp or _Distributed()
        self.progress = progress
        self.clock = clock
        self.out = Path(cfg.out_dir)
        o = cfg.optim
        self.optimizer = torch.optim.RAdam(model.parameters(), lr=o.lr, weight_decay=o.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.MultiStepLR(self.optimizer, list(o.lr_milestones), o.lr_gamma)
        self.state: dict = self._fresh_state()
        self.net: torch.nn.Module = model
        if self.ddp.enabled:
            self.net = torch.nn.parallel.DistributedDataParallel(model)
        model.train()
        self.max_steps = 0
        self.stop_reason: str | None = None
        self._signalled = False
        self._t_start = clock()
        self._batches: tuple[tuple[int, int], list[list[int]]] | None = None

    @classmethod
    def from_config(cls, cfg: TrainConfig, *, progress: bool = False,
                    clock: Callable[[], float] = time.perf_counter) -> Trainer:
        """Joins torchrun's process group (if any), reads the training set, seeds and builds the network.

        Raises:
            ConfigError, DatasetError: as :func:`training_set`, before anything is written.
        """
        ddp = _Distributed()
        try:
            if ddp.rank == 0:
                Path(cfg.out_dir).mkdir(parents=True, exist_ok=True)
            ts = training_set(cfg.data)
            if cfg.optim.threads:
                torch.set_num_threads(cfg.optim.threads)
            torch.manual_seed(cfg.optim.seed)
            model = build_model(cfg)
            if cfg.optim.init_weights:
                model.load_state_dict(load_checkpoint(cfg.optim.init_weights)["state_dict"])
        except BaseException:
            ddp.close()
            raise
        return cls(cfg, model, ts, ddp=ddp, progress=progress, clock=clock)

    def _fresh_state(self) -> dict:
        return {"epoch": 0, "step": 0, "epoch_step": 0, "batch_size": self.cfg.optim.batch_size, "best": -1.0,
                "wall_s": 0.0, "epoch_totals": _zero_totals()}

    # ------------------------------------------------------------------ data of an epoch

    def epoch_batches(self) -> list[list[int]]:
        """The current epoch's global batches, in order (seeded by ``(optim.seed, epoch)``)."""
        key = (self.state["epoch"], self.state["batch_size"])
        if self._batches is None or self._batches[0] != key:
            epoch, bs = key
            rng = np.random.default_rng([self.cfg.optim.seed, epoch])
            n = self.cfg.optim.batches_per_epoch or max(1, len(self.ts) // bs)
            if isinstance(self.ts, ScanTrainingSet):
                self._batches = (key, self.ts.batches(bs, n, rng))
            else:
                self._batches = (key, pair_batches(self.ts, bs, n, rng))
        return self._batches[1]

    def _batch_order(self) -> dict:
        """What rebuilds the current epoch's batch order, and a digest to check it by."""
        batches = self.epoch_batches()
        return {"seed": [self.cfg.optim.seed, self.state["epoch"]], "batch_size": self.state["batch_size"],
                "n_batches": len(batches), "digest": _batches_digest(batches)}

    # ------------------------------------------------------------------ step, epoch, fit

    def step(self, batch: list[int]) -> dict:
        """One optimizer step on a global batch at the current position; advances the position.

        This process trains on its share of the batch's pairs, with augmentation drawn from
        ``(optim.seed, epoch, epoch_step, rank)``. Returns this process's figures: ``step``
        (after this one), ``loss``, ``triplets``, ``active`` and ``clouds``.
        """
        cfg, s = self.cfg, self.state
        aug_rng = np.random.default_rng([cfg.optim.seed, s["epoch"], s["epoch_step"], self.ddp.rank])
        local = _share(batch, self.ddp)
        a = cfg.augment
        if isinstance(self.ts, ScanTrainingSet):  # prepared clouds and neighbourhoods come cached
            clouds, geometry = self.ts.inputs(local, aug_rng, a.jitter_sigma, a.jitter_clip, a.translation)
        else:
            clouds = np.stack([augment(c, aug_rng, a) for c in _load_clouds([self.ts.paths[i] for i in local])])
            geometry = None
        if isinstance(self.model, RPRNet):
            desc = self.net(torch.from_numpy(clouds), geometry if geometry is not None else self.model.geometry(clouds))
        else:
            desc = self.net(torch.from_numpy(clouds).float())
        pos, neg = batch_masks(self.ts, local)
        loss, stats = batch_hard_triplet_loss(desc, pos, neg, cfg.optim.margin)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        s["step"] += 1
        s["epoch_step"] += 1
        return {"step": s["step"], "loss": float(loss.detach()), "triplets": stats["triplets"],
                "active": stats["active"], "clouds": len(local)}

    def request_stop(self) -> None:
        """Stop after the step in progress, with a checkpoint (what SIGINT and SIGTERM do)."""
        self._signalled = True

    def _agree(self, metrics: dict | None) -> tuple[dict, str | None]:
        """Sum a step's figures over all processes and agree whether to stop now.

        One collective: every rank adds its "signalled" flag, rank 0 alone its "budget spent"
        flag, so each rank gets the same answer whatever its own clock says.
        """
        budget = self.cfg.optim.max_wall_minutes
        spent = self.ddp.rank == 0 and budget > 0 and self.clock() - self._t_start > 60 * budget
        m = metrics or {}
        signalled, over, loss, triplets, active, clouds = self.ddp.sum(
            [float(self._signalled), float(spent), m.get("loss", 0.0) * m.get("triplets", 0),
             float(m.get("triplets", 0)), float(m.get("active", 0)), float(m.get("clouds", 0))])
        reason = None
        if signalled:
            reason = STOP_INTERRUPTED
        elif over:
            reason = STOP_BUDGET
        elif self.max_steps and self.state["step"] >= self.max_steps:
            reason = STOP_MAX_STEPS
        return {"loss": loss, "triplets": int(triplets), "active": int(active), "clouds": int(clouds)}, reason

    def epoch(self) -> dict | None:
        """Train the rest of the current epoch, from the step the trainer stands at.

        Returns the epoch's record (also appended to ``log.jsonl``; ``last.pt`` and, after a
        validation that improved, ``best.pt`` are saved), or None when a stop came before the
        epoch's last step: then ``last.pt`` holds the position and :attr:`stop_reason` says why.
        """
        from tqdm import tqdm

        batches = self.epoch_batches()
        s = self.state
        totals = s["epoch_totals"]
        epoch, bs = s["epoch"], s["batch_size"]
        t_epoch, clouds_here = time.perf_counter(), 0
        bar = tqdm(total=len(batches), initial=s["epoch_step"], desc=f"epoch {epoch + 1}/{self.cfg.optim.epochs}",
                   disable=not self.progress or self.ddp.rank != 0, unit="batch", dynamic_ncols=True)
        try:
            while s["epoch_step"] < len(batches):
                summed, reason = self._agree(self.step(batches[s["epoch_step"]]))
                for k in ("loss", "triplets", "active", "clouds"):
                    totals[k] += summed[k]
                totals["steps"] += 1
                clouds_here += summed["clouds"]
                bar.update(1)
                bar.set_postfix(loss=f"{totals['loss'] / max(1, totals['triplets']):.3f}",
                                active=f"{totals['active'] / max(1, totals['triplets']):.0%}", bs=bs,
                                cps=f"{clouds_here / (time.perf_counter() - t_epoch):.1f}")
                if reason:
                    self.stop_reason = reason
                    break
        finally:
            bar.close()
        if s["epoch_step"] < len(batches):  # stopped within the epoch: keep the position
            s["wall_s"] = self.clock() - self._t_start
            self.save_checkpoint("last.pt")
            self.ddp.barrier()
            return None
        active_share = totals["active"] / max(1, totals["triplets"])
        self.scheduler.step()
        s.update(epoch=epoch + 1, epoch_step=0, epoch_totals=_zero_totals(), wall_s=self.clock() - self._t_start,
                 batch_size=next_batch_size(bs, active_share, self.cfg.optim))
        record = {"epoch": epoch + 1, "step": s["step"], "loss": totals["loss"] / max(1, totals["triplets"]),
                  "active_share": active_share, "batch_size": bs, "next_batch_size": s["batch_size"],
                  "clouds_per_s": clouds_here / (time.perf_counter() - t_epoch),
                  "lr": self.scheduler.get_last_lr()[0], "wall_s": round(s["wall_s"], 1)}
        o = self.cfg.optim
        if self.ddp.rank == 0 and o.val_every and (epoch + 1) % o.val_every == 0:
            if self.cfg.data.kind == "scans":
                record["val"] = validate_scans(self.model, self.cfg.data.val_dir or self.cfg.data.dir)
                score = record["val"]["score"]
            else:
                record["val"] = validate(self.model, self.cfg.data.val_dir or self.cfg.data.dir)
                score = record["val"]["none"]["recall_at_1pct"]
            if score > s["best"]:
                s["best"] = score
                self.save_checkpoint("best.pt", {"val": record["val"]})
        if self.ddp.rank == 0:
            with (self.out / "log.jsonl").open("a") as f:
                f.write(json.dumps(record) + "\n")
            log.info("epoch %d: %s", epoch + 1, json.dumps(record))
        self.save_checkpoint("last.pt")
        self.ddp.barrier()
        return record

    def fit(self, max_steps: int = 0) -> dict:
        """Train to ``optim.epochs`` or a stop; returns the summary :func:`train` returns.

        Args:
            max_steps: stop once ``state["step"]`` reaches this (0: no limit); within an epoch
                the position is checkpointed and a resume continues from it.
        """
        self.max_steps, self.stop_reason, self._signalled = max_steps, None, False
        summary: dict = {"epochs": [], "out_dir": str(self.out)}
        with self._stop_signals():
            try:
                while self.state["epoch"] < self.cfg.optim.epochs:
                    if max_steps and self.state["step"] >= max_steps:
                        self.stop_reason = STOP_MAX_STEPS
                        break
                    record = self.epoch()
                    if record is None:
                        break
                    summary["epochs"].append(record)
                    if self.stop_reason is None:  # the budget may have run out in validation
                        _, self.stop_reason = self._agree(None)
                    if self.stop_reason:
                        break
            except KeyboardInterrupt:  # a second signal: save the position as it stands
                self.state["wall_s"] = self.clock() - self._t_start
                self.save_checkpoint("last.pt")
                self.stop_reason = STOP_INTERRUPTED
        s = self.state
        where = f"epoch {s['epoch'] + 1}, step {s['epoch_step']} of it" if s["epoch_step"] else f"after epoch {s['epoch']}"
        if self.stop_reason == STOP_BUDGET:
            log.info("wall-clock budget of %.0f min reached (%s, step %d)", self.cfg.optim.max_wall_minutes,
                     where, s["step"])
            summary["budget_reached"] = True
        elif self.stop_reason == STOP_INTERRUPTED:
            log.warning("interrupted: saved %s (%s, step %d); continue with --resume", self.out / "last.pt",
                        where, s["step"])
            summary["interrupted"] = True
        summary.update(state=copy.deepcopy(s), stop=self.stop_reason,
                       weights_digest=state_digest(self.model.state_dict()))
        return summary

    @contextlib.contextmanager
    def _stop_signals(self):
        """SIGINT/SIGTERM: the first asks for a stop after the step, a second interrupts."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return

        def handler(signum, frame):
            if self._signalled:
                raise KeyboardInterrupt
            self._signalled = True

        previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
        for sig in previous:
            signal.signal(sig, handler)
        try:
            yield
        finally:
            for sig, h in previous.items():
                signal.signal(sig, h if h is not None else signal.SIG_DFL)

    # ------------------------------------------------------------------ checkpoints

    def save_checkpoint(self, name: str, extra_meta: dict | None = None) -> Path | None:
        """Write ``out_dir/name`` (rank 0 only; no collective): weights, optimizer, schedule,
        position, what rebuilds the epoch's batch order, torch's random state. Returns its path
        (None on other ranks)."""
        if self.ddp.rank != 0:
            return None
        state = copy.deepcopy(self.state)
        state["batch_order"] = self._batch_order()
        meta = {"train_config": self.cfg.to_dict(), "train_state": state, **(extra_meta or {})}
        path = self.out / name
        save_checkpoint(path, self.model, meta=meta,
                        extra={"optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                               "train_state": state, "torch_rng": torch.get_rng_state()})
        return path

    def load_checkpoint(self, path: str | Path) -> None:
        """Continue from a checkpoint of :meth:`save_checkpoint` (older ones: at their epoch's start)."""
        ckpt = load_checkpoint(path)
        self.model.load_state_dict(ckpt["state_dict"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        state = self._fresh_state()
        state.update({k: v for k, v in ckpt["train_state"].items() if k != "batch_order"})
        self.state = state
        if "torch_rng" in ckpt:
            torch.set_rng_state(ckpt["torch_rng"])
        self._t_start = self.clock() - state["wall_s"]
        saved = ckpt["train_state"].get("batch_order")
        if state["epoch_step"] and saved and saved.get("digest") != self._batch_order()["digest"]:
            log.warning("%s: the training set or its seed changed since the checkpoint; epoch %d continues at "
                        "step %d with a different batch order", path, state["epoch"] + 1, state["epoch_step"])

    def resume(self) -> bool:
        """Load ``out_dir/last.pt`` if it exists (True), else warn and keep the fresh start."""
        last = self.out / "last.pt"
        if not last.is_file():
            log.warning("--resume given but %s does not exist: starting afresh", last)
            return False
        self.load_checkpoint(last)
        s = self.state
        log.info("resumed from %s at epoch %d (step %d of it), step %d", last, s["epoch"] + 1, s["epoch_step"],
                 s["step"])
        return True

    def close(self) -> None:
        """Leave the process group if this trainer joined it."""
        self.ddp.close()


def train(cfg: TrainConfig, resume: bool = False, progress: bool = True, max_steps: int = 0) -> dict:
    """Train, checkpointing every epoch (and on a stop within one) into ``cfg.out_dir``; returns a summary.

    Args:
        resume: continue from ``out_dir/last.pt`` (weights, optimizer, schedule, batch size and
            the step within the epoch).
        max_steps: stop after this many optimizer steps in total (0: no limit), for tests.

    Returns:
        ``epochs`` (this call's epoch records), ``out_dir``, ``state`` (the position),
        ``weights_digest``, ``stop`` (None, ``max_steps``, ``budget`` or ``interrupted``) and,
        as before, ``budget_reached`` / ``interrupted`` when true.
    """
    trainer = Trainer.from_config(cfg, progress=progress)
    try:
        if resume:
            trainer.resume()
        return trainer.fit(max_steps=max_steps)
    finally:
        trainer.close()


def _share(batch: list[int], ddp: _Distributed) -> list[int]:
    """This process's pairs of a global batch (pairs stay together for the mining)."""
    pairs = [batch[i:i + 2] for i in range(0, len(batch), 2)]
    return [x for p in pairs[ddp.rank::ddp.world] for x in p]


def export_weights(checkpoint: str | Path, target: str | Path) -> str:
    """Strip a training checkpoint to weights + config + meta (what the package ships)."""
    ckpt = load_checkpoint(checkpoint)
    model = RPRNet(NetworkConfig.from_dict(ckpt["config"]))
    model.load_state_dict(ckpt["state_dict"])
    save_checkpoint(target, model, meta=ckpt.get("meta", {}))
    return state_digest(model.state_dict())

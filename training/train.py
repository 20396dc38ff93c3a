"""Training RPR-Net with the paper's recipe.

Triplet margin loss on descriptor distances with batch-hard mining inside batches built from
positive pairs; dynamic batch sizing (start at 16, grow by 40% after an epoch whose share of
active triplets fell below 70%, up to 96); RAdam with a step learning-rate schedule; random
jitter, translation, point removal and erasing. Checkpoints carry optimizer, schedule, batch
size and random state, so ``--resume`` continues where a run stopped (Ctrl-C saves first).
The same entry point runs under ``torchrun`` with DistributedDataParallel (gloo on CPU,
NCCL on GPUs): each process trains on its share of every batch's pairs.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from datasets.errors import DatasetError
from model.encoder import Encoder, load_checkpoint, save_checkpoint, state_digest
from model.errors import ConfigError
from model.network import NetworkConfig, RPRNet

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class DataConfig:
    dir: str = ""  # a dataset folder with training sets (`rpr-data sets DIR` writes DIR/sets/)
    sets: str = "training"  # which set file: training (ours), training_baseline or training_refined
    val_dir: str = ""  # held-out dataset for validation recall; empty: data.dir's test sets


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
        (0 <= a.removal_max < 1, "augment.removal_max", "in [0, 1)", a.removal_max),
        (0 <= a.erase_probability <= 1, "augment.erase_probability", "in [0, 1]", a.erase_probability),
    ]
    for ok, key, expected, found in rules:
        if not ok:
            raise ConfigError(f"{key}: expected {expected}, found {found!r}")
    if not d.dir:
        raise ConfigError("data.dir: a dataset folder is required")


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


def training_set(cfg: DataConfig) -> TrainingSet:
    """The training tuples of ``cfg.dir`` (positives within 10 m, negatives beyond 50 m).

    Raises:
        ConfigError: the folder or its training sets are missing (named with the fix).
        DatasetError: the sets hold too few usable tuples.
    """
    from datasets.sets import read_sets

    root = Path(cfg.dir)
    if not root.is_dir():
        raise ConfigError(f"data.dir: {root} is not a folder")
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


def batch_masks(ts: TrainingSet, batch: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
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
    """Rank and world size, from torchrun's environment; a no-op outside it."""

    def __init__(self):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.enabled = self.world > 1
        if self.enabled and not dist.is_initialized():
            backend = "nccl" if torch.cuda.is_available() else "gloo"
            dist.init_process_group(backend)

    def sum(self, values: list[float]) -> list[float]:
        if not self.enabled:
            return values
        t = torch.tensor(values, dtype=torch.float64)
        dist.all_reduce(t)
        return t.tolist()

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()

    def close(self) -> None:
        if self.enabled and dist.is_initialized():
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


def train(cfg: TrainConfig, resume: bool = False, progress: bool = True, max_steps: int = 0) -> dict:
    """Train, checkpointing every epoch into ``cfg.out_dir``; returns a summary.

    Args:
        resume: continue from ``out_dir/last.pt`` (weights, optimizer, schedule, batch size).
        max_steps: stop after this many optimizer steps in total (0: no limit), for tests.
    """
    from tqdm import tqdm

    ddp = _Distributed()
    out = Path(cfg.out_dir)
    if ddp.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    ts = training_set(cfg.data)
    torch.manual_seed(cfg.optim.seed)
    if cfg.model == "rprnet":
        model = RPRNet(cfg.network)
    else:
        from training.baselines.pointnetvlad import PointNetVLAD

        model = PointNetVLAD()
    optimizer = torch.optim.RAdam(model.parameters(), lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, list(cfg.optim.lr_milestones), cfg.optim.lr_gamma)
    state = {"epoch": 0, "step": 0, "batch_size": cfg.optim.batch_size, "best": -1.0, "wall_s": 0.0}
    last = out / "last.pt"
    if resume and last.is_file():
        ckpt = load_checkpoint(last)
        model.load_state_dict(ckpt["state_dict"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        state.update(ckpt["train_state"])
        log.info("resumed from %s at epoch %d, step %d", last, state["epoch"], state["step"])
    elif resume:
        log.warning("--resume given but %s does not exist: starting afresh", last)
    net: torch.nn.Module = model
    if ddp.enabled:
        net = torch.nn.parallel.DistributedDataParallel(model)
    model.train()

    def save(name: str, extra_meta: dict | None = None) -> None:
        if ddp.rank != 0:
            return
        meta = {"train_config": cfg.to_dict(), "train_state": dict(state), **(extra_meta or {})}
        save_checkpoint(out / name, model, meta=meta,
                        extra={"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                               "train_state": dict(state)})

    log_path = out / "log.jsonl"
    summary: dict = {"epochs": [], "out_dir": str(out)}
    t_start = time.perf_counter() - state["wall_s"]
    n_batches = cfg.optim.batches_per_epoch
    try:
        while state["epoch"] < cfg.optim.epochs:
            epoch = state["epoch"]
            rng = np.random.default_rng([cfg.optim.seed, epoch])
            bs = state["batch_size"]
            batches = pair_batches(ts, bs, n_batches or max(1, len(ts) // bs), rng)
            aug_rng = np.random.default_rng([cfg.optim.seed, epoch, ddp.rank])
            totals = {"loss": 0.0, "triplets": 0, "active": 0, "clouds": 0, "steps": 0}
            bar = tqdm(batches, desc=f"epoch {epoch + 1}/{cfg.optim.epochs}", disable=not progress or ddp.rank != 0,
                       unit="batch", dynamic_ncols=True)
            t_epoch = time.perf_counter()
            for batch in bar:
                local = _share(batch, ddp)
                clouds = np.stack([augment(c, aug_rng, cfg.augment) for c in _load_clouds([ts.paths[i] for i in local])])
                if isinstance(model, RPRNet):
                    desc = net(torch.from_numpy(clouds), model.geometry(clouds))
                else:
                    desc = net(torch.from_numpy(clouds).float())
                pos, neg = batch_masks(ts, local)
                loss, stats = batch_hard_triplet_loss(desc, pos, neg, cfg.optim.margin)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                state["step"] += 1
                totals["loss"] += float(loss.detach()) * stats["triplets"]
                totals["triplets"] += stats["triplets"]
                totals["active"] += stats["active"]
                totals["clouds"] += len(local)
                totals["steps"] += 1
                share = totals["active"] / max(1, totals["triplets"])
                bar.set_postfix(loss=f"{totals['loss'] / max(1, totals['triplets']):.3f}", active=f"{share:.0%}",
                                bs=bs, cps=f"{totals['clouds'] / (time.perf_counter() - t_epoch):.1f}")
                if max_steps and state["step"] >= max_steps:
                    break
                if cfg.optim.max_wall_minutes and time.perf_counter() - t_start > 60 * cfg.optim.max_wall_minutes:
                    break
            loss_sum, trip, active, clouds_n = ddp.sum([totals["loss"], totals["triplets"], totals["active"],
                                                        totals["clouds"]])
            active_share = active / max(1, trip)
            scheduler.step()
            state["epoch"] = epoch + 1
            state["batch_size"] = next_batch_size(bs, active_share, cfg.optim)
            state["wall_s"] = time.perf_counter() - t_start
            record = {"epoch": epoch + 1, "step": state["step"], "loss": loss_sum / max(1, trip),
                      "active_share": active_share, "batch_size": bs, "next_batch_size": state["batch_size"],
                      "clouds_per_s": clouds_n / (time.perf_counter() - t_epoch), "lr": scheduler.get_last_lr()[0],
                      "wall_s": round(state["wall_s"], 1)}
            val_dir = cfg.data.val_dir or cfg.data.dir
            if ddp.rank == 0 and cfg.optim.val_every and (epoch + 1) % cfg.optim.val_every == 0:
                record["val"] = validate(model, val_dir)
                score = record["val"]["none"]["recall_at_1pct"]
                if score > state["best"]:
                    state["best"] = score
                    save("best.pt", {"val": record["val"]})
            summary["epochs"].append(record)
            if ddp.rank == 0:
                with log_path.open("a") as f:
                    f.write(json.dumps(record) + "\n")
                log.info("epoch %d: %s", epoch + 1, json.dumps(record))
            save("last.pt")
            ddp.barrier()
            if max_steps and state["step"] >= max_steps:
                break
            if cfg.optim.max_wall_minutes and state["wall_s"] > 60 * cfg.optim.max_wall_minutes:
                log.info("wall-clock budget of %.0f min reached after epoch %d", cfg.optim.max_wall_minutes,
                         state["epoch"])
                summary["budget_reached"] = True
                break
    except KeyboardInterrupt:
        state["wall_s"] = time.perf_counter() - t_start
        save("last.pt")
        log.warning("interrupted: saved %s (epoch %d, step %d); continue with --resume", last,
                    state["epoch"], state["step"])
        summary["interrupted"] = True
    finally:
        ddp.close()
    summary.update(state=state, weights_digest=state_digest(model.state_dict()))
    return summary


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

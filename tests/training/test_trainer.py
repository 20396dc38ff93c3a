"""The Trainer: resume within an epoch at the next step, and stops agreed by all DDP ranks."""

import json
import multiprocessing as mp
import signal
import socket
from datetime import timedelta

import pytest
import torch

from model.encoder import load_checkpoint, state_digest
from training.train import Trainer, config_from_dict, train

TINY_NET = {"n_seeds": 128, "k": 16, "channels": 16, "hidden": 4, "rif_hidden": 8, "attention_reduction": 4}
# augmentation on: a resume must also reproduce each step's random draws
AUGMENT = {"jitter_sigma": 0.001, "translation": 0.01, "removal_max": 0.1, "erase_probability": 0.5}
EPOCHS, PER_EPOCH = 2, 4  # 8 steps; the stops below come after step 3, inside epoch 1


def config(town, out, **optim):
    return config_from_dict({"out_dir": str(out), "data": {"dir": str(town)}, "network": TINY_NET,
                             "augment": AUGMENT,
                             "optim": {"epochs": EPOCHS, "batch_size": 8, "batches_per_epoch": PER_EPOCH,
                                       "val_every": 0, "lr": 3e-3, **optim}})


class Recording(Trainer):
    """Records (epoch, step within it, global step, batch) of every step; can act before one."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.seen: list = []
        self.before_step: dict = {}  # global step number -> callable(trainer), run before that step

    def step(self, batch):
        action = self.before_step.get(self.state["step"] + 1)
        if action:
            action(self)
        position = (self.state["epoch"], self.state["epoch_step"])
        metrics = super().step(batch)
        self.seen.append([*position, metrics["step"], list(batch)])
        return metrics


def _log_epochs(out):
    return [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def straight(small_town, tmp_path_factory):
    """An uninterrupted run: its steps, summary and per-epoch log."""
    out = tmp_path_factory.mktemp("straight")
    trainer = Recording.from_config(config(small_town, out))
    summary = trainer.fit()
    trainer.close()
    return trainer.seen, summary, _log_epochs(out)


def _raise_signal(trainer):
    signal.raise_signal(signal.SIGTERM)  # a scheduler's notice: finish the step, save, stop


def _hard_interrupt(trainer):
    raise KeyboardInterrupt  # before step 4 does anything: the position is after step 3


@pytest.mark.parametrize("how", ["max_steps", "budget", "signal", "keyboard_interrupt"])
def test_resume_within_an_epoch_continues_at_the_next_step(small_town, tmp_path, straight, how):
    seen_straight, summary_straight, log_straight = straight
    assert [s[2] for s in seen_straight] == list(range(1, EPOCHS * PER_EPOCH + 1))
    out = tmp_path / "run"
    if how == "budget":  # a fake clock: every step takes a minute; 2.5 minutes allowed
        holder: dict = {}
        trainer = Recording.from_config(config(small_town, out, max_wall_minutes=2.5),
                                        clock=lambda: 60.0 * holder["t"].state["step"] if holder else 0.0)
        holder["t"] = trainer
    else:
        trainer = Recording.from_config(config(small_town, out))
    trainer.before_step = {"signal": {3: _raise_signal}, "keyboard_interrupt": {4: _hard_interrupt}}.get(how, {})
    first = trainer.fit(max_steps=3 if how == "max_steps" else 0)
    trainer.close()
    expected_stop = {"max_steps": "max_steps", "budget": "budget"}.get(how, "interrupted")
    assert first["stop"] == expected_stop
    assert first.get("budget_reached", False) == (how == "budget")
    assert first.get("interrupted", False) == (how in ("signal", "keyboard_interrupt"))
    assert first["state"]["step"] == 3 and first["state"]["epoch"] == 0 and first["state"]["epoch_step"] == 3
    assert first["epochs"] == [] and not (out / "log.jsonl").exists()  # no record of a partial epoch
    assert trainer.seen == seen_straight[:3]
    ckpt = load_checkpoint(out / "last.pt")
    assert ckpt["train_state"]["epoch_step"] == 3 and ckpt["train_state"]["step"] == 3
    assert ckpt["train_state"]["batch_order"]["seed"] == [0, 0]
    assert ckpt["train_state"]["epoch_totals"]["steps"] == 3

    resumed = Recording.from_config(config(small_town, out))  # no budget this time
    assert resumed.resume()
    second = resumed.fit()
    resumed.close()
    assert second["stop"] is None
    # the step counter continues, and the batches are exactly those an uninterrupted run trains next
    assert resumed.seen == seen_straight[3:]
    assert second["state"]["step"] == EPOCHS * PER_EPOCH and second["state"]["epoch"] == EPOCHS
    # the interrupted epoch's record counts all its steps (the active share sizes the next batch)
    log = _log_epochs(out)
    assert [r["epoch"] for r in log] == [1, 2]
    for mine, theirs in zip(log, log_straight, strict=True):
        for key in ("step", "loss", "active_share", "batch_size", "next_batch_size", "lr"):
            assert mine[key] == pytest.approx(theirs[key], rel=1e-12), key
    # deterministic on CPU: the same weights as the uninterrupted run
    assert second["weights_digest"] == summary_straight["weights_digest"]


def test_train_wrapper_resumes_mid_epoch(small_town, tmp_path, straight):
    _, summary_straight, _ = straight
    cfg = config(small_town, tmp_path / "run")
    first = train(cfg, progress=False, max_steps=5)  # epoch 2, step 1 of it
    assert (first["state"]["epoch"], first["state"]["epoch_step"], first["state"]["step"]) == (1, 1, 5)
    assert [r["epoch"] for r in first["epochs"]] == [1]
    second = train(cfg, resume=True, progress=False)
    assert [r["epoch"] for r in second["epochs"]] == [2] and second["state"]["step"] == 8
    assert second["weights_digest"] == summary_straight["weights_digest"]
    again = train(cfg, resume=True, progress=False)  # finished: nothing more to do
    assert again["epochs"] == [] and again["state"]["step"] == 8


# --------------------------------------------------------------------------- DDP (gloo, 2 CPU processes)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, town: str, root: str) -> None:
    import os
    from pathlib import Path

    import torch.distributed as dist

    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world,
                            timeout=timedelta(seconds=60))
    root_ = Path(root)
    result: dict = {}

    def run(name, trainer, resume=False, **fit):
        if resume:
            trainer.resume()
        summary = trainer.fit(**fit)
        trainer.close()  # the group is the caller's: stays open
        result[name] = {"stop": summary["stop"], "state": summary["state"], "seen": trainer.seen,
                        "digest": summary["weights_digest"],
                        "params": state_digest(dict(trainer.model.named_parameters()))}

    # A: a wall-clock budget. Rank 1's clock says the budget is long spent (alone it would stop
    # after step 1 and leave rank 0 waiting in the next all-reduce); rank 0's says a minute per
    # step, 2.5 allowed: both must stop after step 3, where rank 0 decides.
    holder: dict = {}
    clock = (lambda: 60.0 * holder["t"].state["step"] if holder else 0.0) if rank == 0 else (lambda: 1e9)
    trainer = Recording.from_config(config(town, root_ / "budget", max_wall_minutes=2.5), clock=clock)
    holder["t"] = trainer
    run("budget", trainer)
    # B: resume that run (mid-epoch) to its end. C: the same run uninterrupted.
    run("resumed", Recording.from_config(config(town, root_ / "budget")), resume=True)
    run("straight", Recording.from_config(config(town, root_ / "straight")))
    # D: SIGTERM reaches rank 1 only, before its step 2: both ranks stop after step 2.
    trainer = Recording.from_config(config(town, root_ / "signal"))
    if rank == 1:
        trainer.before_step = {2: _raise_signal}
    run("signal", trainer)
    dist.destroy_process_group()
    (root_ / f"rank{rank}.json").write_text(json.dumps(result))


def test_ddp_ranks_agree_on_stops_and_resume_within_an_epoch(small_town, tmp_path):
    ctx = mp.get_context("spawn")
    port = _free_port()
    procs = [ctx.Process(target=_ddp_worker, args=(r, 2, port, str(small_town), str(tmp_path))) for r in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=240)
    hung = [p.pid for p in procs if p.is_alive()]
    for p in procs:
        if p.is_alive():
            p.kill()
            p.join()
    assert not hung, f"ranks {hung} did not finish (a deadlock?)"
    assert [p.exitcode for p in procs] == [0, 0]
    ranks = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]
    for r in ranks:
        assert r["budget"]["stop"] == "budget"
        assert (r["budget"]["state"]["step"], r["budget"]["state"]["epoch_step"]) == (3, 3)
        assert [s[2] for s in r["budget"]["seen"]] == [1, 2, 3]
        assert r["resumed"]["stop"] is None and r["resumed"]["state"]["step"] == EPOCHS * PER_EPOCH
        assert r["budget"]["seen"] + r["resumed"]["seen"] == r["straight"]["seen"]
        assert r["resumed"]["digest"] == r["straight"]["digest"]
        assert r["signal"]["stop"] == "interrupted" and r["signal"]["state"]["step"] == 2
    # the replicas' parameters stay equal (BatchNorm's running averages are each rank's own until
    # DDP broadcasts rank 0's at the next forward; rank 0's are the ones saved)
    assert ranks[0]["straight"]["params"] == ranks[1]["straight"]["params"]
    assert [json.loads(x)["epoch"] for x in (tmp_path / "budget" / "log.jsonl").read_text().splitlines()] == [1, 2]

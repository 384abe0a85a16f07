"""DDP helpers: torchrun environment, batch sharding, and 2-process gloo runs on CPU.

The multi-process tests launch `torch.distributed.run` (torchrun) in a subprocess, so they go
through the same environment variables and `ddp_setup` as a real job.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from egophi.learn.data.dataset import ObjectBatchSampler
from egophi.learn.train.distributed import (
    DistInfo,
    ShardedBatchSampler,
    env_dist_info,
    save_on_main,
    shard_batch_list,
    shard_batches,
)
from egophi.sim.core.errors import InputError

GRAD_TOL = 1e-6  # max |DDP grad - single-process grad|, float32, same global batch


# ---------------------------------------------------------------------------------------------
# Pure pieces
# ---------------------------------------------------------------------------------------------

def test_env_dist_info_reads_torchrun_variables():
    assert env_dist_info({}) == (0, 1, 0, 1)
    env = {"RANK": "3", "WORLD_SIZE": "4", "LOCAL_RANK": "1", "LOCAL_WORLD_SIZE": "2",
           "MASTER_ADDR": "localhost", "MASTER_PORT": "29500"}
    assert env_dist_info(env) == (3, 4, 1, 2)
    with pytest.raises(InputError, match="RANK=4"):
        env_dist_info({**env, "RANK": "4"})
    with pytest.raises(InputError, match="WORLD_SIZE='two'"):
        env_dist_info({**env, "WORLD_SIZE": "two"})
    with pytest.raises(InputError, match="MASTER_PORT is not set"):
        env_dist_info({k: v for k, v in env.items() if k != "MASTER_PORT"})


@pytest.mark.parametrize("n, world", [(7, 2), (8, 4), (3, 4), (1, 1), (0, 2)])
def test_shard_batch_list_gives_every_rank_the_same_count(n, world):
    batches = [[i] for i in range(n)]
    shards = [shard_batch_list(batches, r, world) for r in range(world)]
    assert len({len(s) for s in shards}) == 1  # no rank waits for another in a collective
    got = [b[0] for s in shards for b in s]
    assert set(got) == set(range(n))  # every batch is seen
    assert len(got) == (-(-n // world) * world if n else 0)  # padded by < world repeats
    dropped = [shard_batch_list(batches, r, world, pad="drop") for r in range(world)]
    assert len({len(s) for s in dropped}) == 1 and sum(map(len, dropped)) == n - n % world
    raw = [shard_batch_list(batches, r, world, pad="none") for r in range(world)]
    assert sorted(b[0] for s in raw for b in s) == list(range(n))  # exact partition


def test_shard_batch_list_rejects_bad_arguments():
    with pytest.raises(ValueError, match="rank"):
        shard_batch_list([[0]], 2, 2)
    with pytest.raises(ValueError, match="pad"):
        shard_batch_list([[0]], 0, 2, pad="wrap")


def test_sharded_object_batches_partition_each_epoch():
    objects = ["a"] * 5 + ["b"] * 6 + ["c"] * 2
    base = ObjectBatchSampler(objects, batch_size=2, shuffle=True, seed=3)
    ranks = [shard_batches(ObjectBatchSampler(objects, 2, shuffle=True, seed=3), r, 2)
             for r in range(2)]
    for epoch in (0, 1):
        base.set_epoch(epoch)
        for s in ranks:
            s.set_epoch(epoch)
        full = base.batches()
        mine = [s.batches() for s in ranks]
        assert len(mine[0]) == len(mine[1]) == -(-len(full) // 2)
        assert mine[0] + mine[1] != [] and all(len({objects[i] for i in b}) == 1 for b in mine[0])
        interleaved = [b for pair in zip(*mine) for b in pair][:len(full)]
        assert interleaved == full  # rank r holds batches r, r + 2, ... of the epoch
    ranks[1].set_epoch(1, skip=2)
    assert list(ranks[1]) == ranks[1].batches()[2:] and len(ranks[1]) == len(ranks[1].batches()) - 2
    assert isinstance(ranks[0], ShardedBatchSampler)


def test_save_on_main_writes_only_from_rank_zero(tmp_path):
    assert not save_on_main(tmp_path / "c.pt", {"x": 1}, DistInfo(rank=1, world_size=2))
    assert not (tmp_path / "c.pt").exists()
    assert save_on_main(tmp_path / "c.pt", {"x": 1}, DistInfo(rank=0, world_size=2))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.pt"]


# ---------------------------------------------------------------------------------------------
# Two gloo processes under torchrun
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def dataset(synthetic_dataset):
    # train: seq00 frames 0, 2 (ball) + seq01 frames 0..3 (pebble); val: seq00
    return synthetic_dataset(3, 4)


def _torchrun(script: str, tmp_path, timeout=240, nproc=2) -> None:
    path = tmp_path / "worker.py"
    path.write_text(textwrap.dedent(script))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone",
           f"--nproc-per-node={nproc}", str(path)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout,
                          cwd=tmp_path)
    assert proc.returncode == 0, (proc.stdout[-2000:], proc.stderr[-4000:])


_JOB_WORKER = """
import json, torch
import egophi.learn.train.fit as train
import egophi.learn.train.train_loop as train_loop
from egophi.learn.data.dataset import EgoPHIDataset, compute_stats
from egophi.learn.model.config import model_config
from egophi.learn.train.distributed import ddp_setup, ddp_teardown, wrap_model
from egophi.learn.train.fit import fit_ddp
from egophi.learn.testing import simple_losses

DATA, OUT = {data!r}, {out!r}
info = ddp_setup(device="cpu")
assert info.world_size == 2 and info.backend == "gloo", info

# 1. gradients of one global batch of 2 pebble frames, one frame per rank
ds = EgoPHIDataset(DATA, "train", compute_stats(DATA))
pebble = [i for i, o in enumerate(ds.object_of) if o == "pebble"][:2]
torch.manual_seed(1000 + info.rank)  # different on purpose: DDP broadcasts rank 0's weights
net = train.build_model("egophi.learn.model.egophi:build_model", model_config("tiny"))
model = wrap_model(net, info)
if info.is_main:
    torch.save(net.state_dict(), OUT + "/init.pt")
local = ds.collate([ds[pebble[info.rank]]])
loss, _ = simple_losses(model(local), local)
loss.backward()
torch.save({{n: p.grad for n, p in net.named_parameters()}}, OUT + f"/grad{{info.rank}}.pt")

# 2. a one-epoch fit_ddp run, counting checkpoint writes on each rank
writes = []
_save = train_loop.save_checkpoint
def counting(path, state):
    writes.append(path.name)
    _save(path, state)
train_loop.save_checkpoint = counting
config = train.TrainConfig(data=DATA, out=OUT + "/run", config="tiny", epochs=1, batch=2,
                           lr=1e-3, seed=5, device="cpu", log_every=1)
result = fit_ddp(config, info)
json.dump({{"writes": writes, "step": result.step, "epoch": result.epoch,
           "losses": result.losses, "val": result.val_losses}},
          open(OUT + f"/rank{{info.rank}}.json", "w"))

# 3. the same run through `egophi-learn fit --ddp` (reuses the group, tears it down at the end)
import contextlib, io
from egophi.learn.cli import main
train_loop.save_checkpoint = _save
buf = io.StringIO()
with contextlib.redirect_stdout(buf):
    rc = main(["fit", "--ddp", "--data", DATA, "--out", OUT + "/cli", "--config", "tiny",
               "--epochs", "1", "--batch", "2", "--lr", "1e-3", "--seed", "5", "--device", "cpu"])
json.dump({{"rc": rc, "stdout": buf.getvalue()}}, open(OUT + f"/cli{{info.rank}}.json", "w"))
ddp_teardown()  # a no-op now
"""


@pytest.fixture(scope="module")
def ddp_job(dataset, tmp_path_factory):
    """One 2-process torchrun job (one start-up for both tests below); its output directory."""
    out = tmp_path_factory.mktemp("ddp_job")
    _torchrun(_JOB_WORKER.format(data=str(dataset), out=str(out)), out, timeout=400)
    return out


def test_ddp_gradients_equal_single_process_gradients(dataset, ddp_job):
    import torch

    from egophi.learn.data.dataset import EgoPHIDataset, compute_stats
    from egophi.learn.model.config import model_config
    from egophi.learn.testing import simple_losses
    from egophi.learn.train.fit import build_model

    net = build_model("egophi.learn.model.egophi:build_model", model_config("tiny"))
    net.load_state_dict(torch.load(ddp_job / "init.pt"))
    net.train()
    ds = EgoPHIDataset(dataset, "train", compute_stats(dataset))
    pebble = [i for i, o in enumerate(ds.object_of) if o == "pebble"][:2]
    batch = ds.collate([ds[i] for i in pebble])  # the same global batch in one process
    loss, _ = simple_losses(net(batch), batch)
    loss.backward()
    ranks = [torch.load(ddp_job / f"grad{r}.pt") for r in range(2)]
    assert ranks[0].keys() == dict(net.named_parameters()).keys()
    worst, scale = 0.0, 0.0
    for name, p in net.named_parameters():
        g0, g1 = ranks[0][name], ranks[1][name]
        assert torch.equal(g0, g1), name  # all-reduce: every rank holds the same gradient
        worst = max(worst, float((g0 - p.grad).abs().max()))
        scale = max(scale, float(p.grad.abs().max()))
    print(f"DDP vs single-process gradients: max |diff| {worst:.2e}, max |grad| {scale:.2e}")
    assert scale > 1e-3  # gradients are not trivially zero
    assert worst <= GRAD_TOL, worst


def test_fit_ddp_two_ranks_writes_one_checkpoint(ddp_job):
    from egophi.learn.train.fit import load_checkpoint, model_from_checkpoint

    r0, r1 = (json.loads((ddp_job / f"rank{r}.json").read_text()) for r in range(2))
    # 6 train frames, batch 2 -> 3 object batches, padded to 4 -> 2 steps on each rank
    assert r0["step"] == r1["step"] == 2 and r0["epoch"] == 1
    assert r0["losses"] == r1["losses"] and all(np.isfinite(r0["losses"]))  # reduced: equal
    assert r0["val"] == r1["val"] and np.isfinite(r0["val"][0])
    assert r1["writes"] == []  # only rank 0 writes checkpoints ...
    assert r0["writes"] == ["best.pt", "checkpoint.pt", "checkpoint.pt"]  # ... each once a time
    run = ddp_job / "run"
    assert sorted(p.name for p in run.iterdir()) == ["best.pt", "checkpoint.pt", "config.json", "tb"]
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert len(ckpt["rng_ranks"]) == 2 and ckpt["ddp"]["world_size"] == 2
    assert not any(k.startswith("module.") for k in ckpt["model"])  # plain state dict
    model, stats, _ = model_from_checkpoint(ckpt, "cpu")  # predict/evaluate can read it
    assert stats.force_scale["left"] > 0
    saved = json.loads((run / "config.json").read_text())
    assert saved["ddp"] == {"world_size": 2, "backend": "gloo"} and saved["batch"] == 2


_RESUME_WORKER = """
import json
from egophi.learn.train.distributed import ddp_setup, ddp_teardown
from egophi.learn.train.fit import TrainConfig, fit_ddp

DATA, OUT = {data!r}, {out!r}
info = ddp_setup(device="cpu")
base = dict(data=DATA, config="tiny", epochs=2, batch=2, lr=1e-3, seed=7, device="cpu")
full = fit_ddp(TrainConfig(out=OUT + "/full", **base), info)
part = fit_ddp(TrainConfig(out=OUT + "/part", max_steps=3, **base), info)
resumed = fit_ddp(TrainConfig(out=OUT + "/part", resume=True, **base), info)
json.dump({{"full": full.losses, "part_step": part.step, "part_epoch": part.epoch,
           "resumed": resumed.losses, "full_val": full.val_losses, "resumed_val": resumed.val_losses}},
          open(OUT + f"/rank{{info.rank}}.json", "w"))
ddp_teardown()
"""


@pytest.mark.slow
def test_fit_ddp_resume_continues_identically(dataset, tmp_path):
    """Three 2-rank runs (full, stopped mid-epoch, resumed): ~25 s on 2 busy cores."""
    _torchrun(_RESUME_WORKER.format(data=str(dataset), out=str(tmp_path)), tmp_path, timeout=400)
    for r in range(2):
        res = json.loads((tmp_path / f"rank{r}.json").read_text())
        assert len(res["full"]) == 4  # 2 steps an epoch on each rank
        assert res["part_step"] == 3 and res["part_epoch"] == 1  # stopped inside epoch 2
        assert res["resumed"] == res["full"]  # bit-identical on CPU
        assert res["resumed_val"] == res["full_val"]


def test_cli_fit_ddp_prints_on_rank_zero_only(ddp_job):
    r0 = json.loads((ddp_job / "rank0.json").read_text())
    c0, c1 = (json.loads((ddp_job / f"cli{r}.json").read_text()) for r in range(2))
    assert c0["rc"] == c1["rc"] == 0
    assert c1["stdout"] == ""  # rank 1 is silent ...
    lines = c0["stdout"].strip().splitlines()  # ... rank 0 reports once
    assert len(lines) == 1 and lines[0].startswith("trained 2 steps / 1 epochs")
    assert f"last loss {r0['losses'][-1]:.4f}" in lines[0]  # the same run as fit_ddp's
    run = ddp_job / "cli"
    assert sorted(p.name for p in run.iterdir()) == [".egophi-output.json", "best.pt", "checkpoint.pt",
                                                    "config.json", "tb"]  # marker: sim.outputs
    assert json.loads((run / "config.json").read_text())["ddp"]["world_size"] == 2

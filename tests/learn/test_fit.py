"""Training on the synthetic fixture with the `tiny` config: loss goes down, resume is exact."""

import dataclasses
import json

import pytest

from egophi.learn.cli import main
from egophi.learn.testing import write_synthetic_dataset
from egophi.learn.train.fit import TrainConfig, fit, load_checkpoint
from egophi.sim.core.errors import InputError
from egophi.sim.formats.dataset import read_dataset_info, write_dataset_info


def _dataset(path, *, val=True, num_sequences=2, num_frames=4):
    # Default: train = 2 frames of seq00 (the fixture keeps every other frame of it).
    write_synthetic_dataset(path, num_sequences=num_sequences, num_frames=num_frames)
    if not val:
        info = read_dataset_info(path)
        write_dataset_info(path, dataclasses.replace(info, splits={k: v for k, v in info.splits.items() if k != "val"}))
    return path


@pytest.fixture(scope="module")
def data(synthetic_dataset):
    return synthetic_dataset(2, 4)  # train = 2 frames of seq00 (every other frame of it)


def test_fit_writes_run_directory(data, tmp_path):
    run = tmp_path / "run"
    result = fit(TrainConfig(data=str(data), out=str(run), config="tiny", epochs=1, batch=2))
    assert result.step == 1 and result.epoch == 1 and len(result.losses) == 1
    saved = json.loads((run / "config.json").read_text())
    assert saved["config"] == "tiny" and saved["lr"] == 1e-4 and saved["weight_decay"] == 1e-4
    ckpt = load_checkpoint(run / "checkpoint.pt")
    for key in ("model", "optimizer", "scheduler", "rng", "state", "stats", "force_scale", "config",
                "model_config", "loss_config"):
        assert key in ckpt
    assert ckpt["force_scale"]["left"] > 0 and ckpt["state"]["epoch"] == 1
    assert (run / "best.pt").is_file() and any((run / "tb").iterdir())


def test_resume_continues_identically(data, tmp_path):
    base = dict(data=str(data), config="tiny", epochs=2, batch=1, lr=1e-3, seed=7)
    full = fit(TrainConfig(out=str(tmp_path / "full"), **base))
    assert full.step == 4  # 2 frames x 2 epochs
    part = fit(TrainConfig(out=str(tmp_path / "part"), max_steps=3, **base))
    assert part.step == 3 and part.epoch == 1  # stopped inside epoch 2
    resumed = fit(TrainConfig(out=str(tmp_path / "part"), resume=True, **base))
    assert resumed.step == 4 and resumed.epoch == 2
    assert resumed.losses == full.losses  # bit-identical on CPU
    assert resumed.val_losses == full.val_losses


def test_resume_with_a_longer_horizon_goes_on_learning(data, tmp_path):
    """A cosine run that ended (learning rate 0) and is resumed with more steps trains again."""
    import torch

    run = str(tmp_path / "run")
    base = dict(data=str(data), out=run, config="tiny", epochs=100, batch=1, lr=1e-3, seed=3,
                schedule="cosine")
    fit(TrainConfig(max_steps=2, **base))
    ended = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert ended["optimizer"]["param_groups"][0]["lr"] == 0.0  # the end of its cosine
    fit(TrainConfig(max_steps=4, resume=True, **base))
    longer = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert longer["state"]["step"] == 4
    moved = max(float((longer["model"][k].float() - v.float()).abs().max())
                for k, v in ended["model"].items() if torch.is_floating_point(v))
    assert moved > 1e-6  # with the saved horizon the rate stays 0 and nothing moves


def test_resume_of_a_finished_run_trains_nothing_and_says_so(data, tmp_path, capsys):
    run = tmp_path / "run"
    args = ["fit", "--data", str(data), "--out", str(run), "--config", "tiny", "--epochs", "100",
            "--batch", "2", "--max-seconds", "1e-6"]
    assert main(args) == 0  # the time limit stops it after its first step
    capsys.readouterr()
    assert main(args + ["--resume"]) == 0
    captured = capsys.readouterr()
    assert "trained 1 steps" in captured.out  # no step past the limit it had already reached
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and "warning" in err[0] and str(run) in err[0] and "nothing trained" in err[0]


def _overfit(tmp_path, steps, **kw):
    from egophi.learn.evaluate.evaluation import evaluate_split

    data = _dataset(tmp_path / "data", val=False, **kw)
    result = fit(TrainConfig(data=str(data), out=str(tmp_path / "run"), config="tiny", epochs=10_000,
                             batch=2, lr=1e-3, max_steps=steps))
    res = evaluate_split(data, "train", tmp_path / "run" / "checkpoint.pt", proximity=False)["results"]
    return result.losses, res["EgoPHI"], res["constant"]


def test_overfit_short(tmp_path):
    """10 steps on 2 frames: the loss falls and hand forces beat the train-mean predictor."""
    losses, model, const = _overfit(tmp_path, 10)
    assert sum(losses[-3:]) < 0.8 * sum(losses[:3])
    assert model["hand_force"]["mae_n"] < const["hand_force"]["mae_n"]


@pytest.mark.slow
def test_overfit_beats_constant_baseline(tmp_path):
    """300 steps on 9 frames of two objects (~15 min on 2 heavily shared CPU cores)."""
    losses, model, const = _overfit(tmp_path, 300, num_sequences=3, num_frames=6)
    print({"first10": sum(losses[:10]) / 10, "last10": sum(losses[-10:]) / 10,
           "model": {k: model[k] for k in ("hand_force", "hand_contact", "object_force", "object_contact")},
           "constant": {k: const[k] for k in ("hand_force", "hand_contact", "object_force", "object_contact")}})
    assert sum(losses[-10:]) < 0.5 * sum(losses[:10])  # batches differ in difficulty: noisy
    assert model["hand_force"]["mae_n"] < const["hand_force"]["mae_n"]
    assert model["hand_contact"]["f1"] > const["hand_contact"]["f1"]


def _cli(capsys, *argv):
    rc = main(list(argv))
    err = capsys.readouterr().err.strip().splitlines()
    return rc, err


def test_cli_bad_inputs(data, tmp_path, capsys):
    rc, err = _cli(capsys, "fit", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "r"))
    assert rc == 2 and len(err) == 1 and "dataset.json" in err[0]
    rc, err = _cli(capsys, "fit", "--data", str(data), "--out", str(tmp_path / "r2"), "--resume")
    assert rc == 2 and len(err) == 1 and "no checkpoint" in err[0]
    info = read_dataset_info(data)
    broken = tmp_path / "broken"
    _dataset(broken)
    write_dataset_info(broken, dataclasses.replace(info, splits={"test": info.splits["test"]}))
    rc, err = _cli(capsys, "fit", "--data", str(broken), "--out", str(tmp_path / "r3"))
    assert rc == 2 and len(err) == 1 and "train split" in err[0]
    rc, err = _cli(capsys, "fit", "--data", str(data), "--out", str(tmp_path / "r4"),
                   "--augment-roll", "200")
    assert rc == 2 and len(err) == 1 and "--augment-roll" in err[0]
    assert not (tmp_path / "r4").exists()  # refused before anything is written


def test_fit_with_single_process_dist_equals_plain_fit(data, tmp_path):
    """The `dist` hook with one process is the plain loop: same losses, same checkpoint keys."""
    import torch

    from egophi.learn.train.distributed import DistInfo

    base = dict(data=str(data), config="tiny", epochs=1, batch=1, lr=1e-3, seed=3, device="cpu")
    plain = fit(TrainConfig(out=str(tmp_path / "plain"), **base))
    hooked = fit(TrainConfig(out=str(tmp_path / "hooked"), **base), dist=DistInfo(device="cpu"))
    assert plain.step == hooked.step == 2 and plain.losses == hooked.losses
    assert plain.val_losses == hooked.val_losses
    a, b = (load_checkpoint(tmp_path / r / "checkpoint.pt") for r in ("plain", "hooked"))
    assert a.keys() == b.keys() and "rng_ranks" not in a and "ddp" not in a  # no DDP extras
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert "ddp" not in json.loads((tmp_path / "hooked" / "config.json").read_text())


def test_cli_ddp_without_torchrun_is_one_process(data, tmp_path, capsys, monkeypatch):
    for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    rc = main(["fit", "--ddp", "--data", str(data), "--out", str(tmp_path / "r"), "--epochs", "1",
               "--batch", "2", "--device", "cpu"])
    out = capsys.readouterr().out.strip().splitlines()
    assert rc == 0 and len(out) == 1 and out[0].startswith("trained 1 steps / 1 epochs")
    assert (tmp_path / "r" / "checkpoint.pt").is_file()


def test_cli_refuses_torchrun_without_ddp(data, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("MASTER_ADDR", "localhost")
    monkeypatch.setenv("MASTER_PORT", "29500")
    rc, err = _cli(capsys, "fit", "--data", str(data), "--out", str(tmp_path / "r"))
    assert rc == 2 and len(err) == 1 and "without --ddp" in err[0]
    assert not (tmp_path / "r").exists()  # refused before anything is written


def test_cli_out_of_memory_is_one_line_naming_the_batch(data, tmp_path, capsys, monkeypatch):
    import torch

    import egophi.learn.train.fit as train_mod

    def oom(config):
        raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 248.00 MiB.")

    monkeypatch.setattr(train_mod, "fit", oom)
    rc, err = _cli(capsys, "fit", "--data", str(data), "--out", str(tmp_path / "r"), "--batch", "32")
    assert rc == 2 and len(err) == 1
    assert "out of memory" in err[0] and "--batch 32" in err[0] and "activation_checkpointing" in err[0]


# The flat config of a run written before the model / loss changes were nested (issue 14), as
# `dataclasses.asdict(TrainConfig(...))` of that code wrote it into config.json and checkpoints.
_LEGACY_CONFIG = {
    "data": "DATA", "out": "RUN", "config": "tiny", "epochs": 1, "batch": 2, "lr": 0.0001,
    "weight_decay": 0.0001, "grad_clip": 1.0, "schedule": "constant", "warmup_steps": 0,
    "max_seconds": 0.0, "val_every": 0, "val_stride": 1, "seed": 0, "device": "auto",
    "resume": False, "early_stop": 0, "workers": 0, "max_steps": 0, "backbone_weights": None,
    "irm": False, "balanced_sampling": False, "log_every": 10, "threads": 0,
    "overrides": "contact_prior=true,pos_weight=2",
    "model_builder": "egophi.learn.model.egophi:build_model",
    "loss_fn": "egophi.learn.losses:compute_losses"}  # learn_move: keep (the former path)


def test_legacy_flat_config_maps_to_the_nested_changes():
    from egophi.learn.model.losses import compute_losses
    from egophi.learn.train.run_config import (
        TrainConfig,
        build_configs,
        import_object,
        train_config_from_dict,
    )

    config = train_config_from_dict({**_LEGACY_CONFIG, "ddp": {"world_size": 2}})
    assert config.model == {"use_irm": False, "contact_prior": True}
    assert config.loss == {"pos_weight": 2.0} and config.epochs == 1 and config.batch == 2
    # the former module path of the default loss (before learn's stage packages) reads as today's
    assert config.loss_fn == TrainConfig("DATA", "RUN").loss_fn
    assert import_object(config.loss_fn) is compute_losses
    model_cfg, loss_cfg = build_configs(config)
    assert not model_cfg.use_irm and model_cfg.contact_prior and loss_cfg.pos_weight == 2.0
    # the flag won over an override of the same field then, and still does
    weights = train_config_from_dict({**_LEGACY_CONFIG, "backbone_weights": "a.pth",
                                      "overrides": "backbone_weights=b.pth"})
    assert weights.model["backbone_weights"] == "a.pth"
    # a config written now round-trips
    assert train_config_from_dict(dataclasses.asdict(config)) == config
    with pytest.raises(InputError, match="TrainConfig.model"):
        build_configs(dataclasses.replace(config, model={"no_such_field": 1}))


def test_legacy_checkpoint_loads_and_resumes(data, tmp_path):
    """A checkpoint whose config is in the flat layout predicts and resumes."""
    import torch

    from egophi.learn.train.checkpoint import model_from_checkpoint, save_checkpoint

    run = tmp_path / "run"
    base = dict(data=str(data), config="tiny", epochs=2, batch=1, seed=1, device="cpu")
    fit(TrainConfig(out=str(run), max_steps=2, model={"use_irm": False, "contact_prior": True},
                    loss={"pos_weight": 2.0}, **base))
    ckpt = load_checkpoint(run / "checkpoint.pt")
    ckpt["config"] = {**_LEGACY_CONFIG, "data": str(data), "out": str(run), "epochs": 2,
                      "batch": 1, "seed": 1, "device": "cpu", "max_steps": 2}
    save_checkpoint(run / "checkpoint.pt", ckpt)
    model, _, model_cfg = model_from_checkpoint(load_checkpoint(run / "checkpoint.pt"), "cpu")
    assert not model_cfg.use_irm and all(torch.isfinite(p).all() for p in model.parameters())
    resumed = fit(TrainConfig(out=str(run), resume=True, max_steps=4, **base))
    assert resumed.step == 4
    after = load_checkpoint(run / "checkpoint.pt")
    assert after["config"]["model"] == {"use_irm": False, "contact_prior": True}
    assert after["config"]["loss"] == {"pos_weight": 2.0}
    assert after["model_config"] == ckpt["model_config"]
    assert after["loss_config"] == ckpt["loss_config"]


def test_cli_model_options_and_set_become_the_nested_changes(tmp_path):
    import argparse

    from egophi.learn.commands.fit import add_arguments, train_config

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    base = ["--data", "D", "--out", "R"]
    plain = train_config(parser.parse_args(base))
    assert plain.model == {} and plain.loss == {}
    args = parser.parse_args(base + ["--no-irm", "--backbone-weights", "w,1.pth", "--set",
                                     "contact_prior=true,pos_weight=3"])
    config = train_config(args)
    assert config.model == {"use_irm": False, "backbone_weights": "w,1.pth", "contact_prior": True}
    assert config.loss == {"pos_weight": 3.0}
    with pytest.raises(InputError, match="use_irm"):
        train_config(parser.parse_args(base + ["--no-irm", "--set", "use_irm=true"]))


@pytest.mark.slow
def test_compiled_fit_equals_the_eager_fit(data, tmp_path, monkeypatch):
    """`fit --compile` trains through `compile_step` (one graph, no break) and takes the eager
    run's steps (aot_eager backend here: inductor needs minutes on CPU)."""
    import egophi.learn.model.compile as compile_module

    calls = []
    original = compile_module.compile_step

    def spy(model, loss_fn, loss_cfg, **options):
        calls.append(type(model).__name__)
        return original(model, loss_fn, loss_cfg, backend="aot_eager", **options)

    monkeypatch.setattr(compile_module, "compile_step", spy)
    base = dict(data=str(data), config="tiny", epochs=1, batch=1, seed=3)
    eager = fit(TrainConfig(out=str(tmp_path / "eager"), **base))
    compiled = fit(TrainConfig(out=str(tmp_path / "compiled"), compile=True, **base))
    assert calls == ["EgoPHI"]
    assert compiled.losses == pytest.approx(eager.losses, rel=1e-4)

"""Training the COUCH networks (synth.training) and `cli.py train` (jobs.train)."""
from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch

import cli
from core.errors import InputError
from core.files import file_sha256
from synth.checkpoint import load_checkpoint
from synth.networks import ContactNet, ControlNet, PoseNet, teacher_forcing_probability, with_dropout
from synth.training import (
    Batches,
    TrainSettings,
    batch_losses,
    contactnet_losses,
    load_samples,
    open_features,
    set_normalisation,
    small_config,
    train_network,
    train_step,
    window_starts,
)

NETWORKS = ("contactnet", "controlnet", "posenet")
SMALL = small_config("starke")
CLASSES = {"contactnet": ContactNet, "controlnet": ControlNet, "posenet": PoseNet}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def features(tmp_path_factory):
    """Three procedural sequences (no contact and both hands to train, the right hand to test)."""
    root = tmp_path_factory.mktemp("training")
    assert cli.main(["dataset", "make", "--out", str(root / "seq"), "--sequences", "3", "--seed", "0"]) == 0
    assert cli.main(["dataset", "build", "--from", f"motions:{root / 'seq'}", "--out", str(root / "features")]) == 0
    return root / "features"


def _model(network: str, folder, config=SMALL, seed: int = 0):
    torch.manual_seed(seed)
    model = CLASSES[network](getattr(config, network), config.layouts())
    set_normalisation(model, folder.stats)
    return model


def _fixed_loss(model, batch) -> float:
    """The batch's loss in eval mode with fixed draws (the ContactNet's noise), so two calls compare."""
    model.eval()
    with torch.no_grad():
        losses = batch_losses(model, batch, teacher_forcing=1.0, noise_generator=torch.Generator().manual_seed(5))
    return float(losses["loss"])


# ---- the datasets ----------------------------------------------------------------------------------
def test_window_starts_tile_each_run_of_valid_pairs_at_the_stride():
    valid = np.array([True] * 7 + [False] + [True] * 5 + [False, True, True])
    assert window_starts(valid, 3, 2).tolist() == [0, 2, 4, 8, 10]
    assert window_starts(valid, 3, 3).tolist() == [0, 3, 8]
    assert window_starts(valid, 8, 1).tolist() == []


def test_samples_hold_the_valid_pairs_and_windows_of_the_split(features):
    folder = open_features(features, SMALL)
    manifest = json.loads((features / "manifest.json").read_text())
    train = [r for r in manifest["sequences"] if r["split"] == "train"]
    pose = load_samples(folder, "posenet", "train", SMALL, TrainSettings.paper("posenet"))
    assert len(pose) == sum(r["valid_pairs"] for r in train)
    assert pose.tensors["x"].shape[1] == SMALL.layouts().posenet_input.total
    # the PoseNet input of a pair is the frame's J..C blocks end to end, its target the stored output
    first = np.load(features / train[0]["file"])
    assert torch.equal(pose.tensors["x"][0, :264], torch.from_numpy(first["J"][0]))
    assert torch.equal(pose.tensors["y"][0], torch.from_numpy(first["posenet_output"][0]))
    control = load_samples(folder, "controlnet", "train", SMALL, TrainSettings.paper("controlnet"))
    assert control.tensors["x"].shape[1:] == (60, SMALL.layouts().controlnet_input.total)
    assert torch.equal(control.tensors["x"][1, 0], torch.from_numpy(first["controlnet"][60]))
    assert torch.equal(control.tensors["y"][1, 59], torch.from_numpy(first["controlnet_output"][119]))
    contact = load_samples(folder, "contactnet", "test", SMALL, TrainSettings.paper("contactnet"))
    test = [r for r in manifest["sequences"] if r["split"] == "test"]
    assert len(contact) == sum(r["contactnet_pairs"] for r in test) >= 1
    # the right-hand take: its right hand has a contact point, its left none
    assert contact.tensors["mask"][0].tolist() == [1, 1, 1, 0, 0, 0]
    # a seated segment without a hand contact (the no-contact take's) teaches the masked loss nothing
    masks = [np.load(features / r["file"])["contactnet_mask"] for r in train]
    assert sum(len(m) for m in masks) > sum(int(m.any(axis=1).sum()) for m in masks)
    train_contact = load_samples(folder, "contactnet", "train", SMALL, TrainSettings.paper("contactnet"))
    assert len(train_contact) == sum(int(m.any(axis=1).sum()) for m in masks) >= 1


def test_another_layout_version_or_fingerprint_or_phases_are_refused(features, tmp_path, capsys):
    manifest = json.loads((features / "manifest.json").read_text())
    for key, value in (("layout_version", "couch-layout-0-starke"), ("layout_fingerprint", "0" * 64)):
        bad = tmp_path / key
        bad.mkdir()
        shutil.copy(features / "stats.npz", bad / "stats.npz")
        (bad / "manifest.json").write_text(json.dumps({**manifest, key: value}))
        code = cli.main(["train", "posenet", "--data", str(bad), "--out", str(tmp_path / "x.safetensors"), "--small"])
        err = capsys.readouterr().err
        assert code == 2 and "manifest.json" in err and "dataset build" in err, err
    with pytest.raises(InputError, match="'starke' local phases.*'ramp'"):
        open_features(features, replace(SMALL, phases="ramp"))
    assert not (tmp_path / "x.safetensors").exists()


def test_a_sequence_missing_its_targets_is_refused_naming_the_file(features, tmp_path):
    manifest = json.loads((features / "manifest.json").read_text())
    shutil.copy(features / "stats.npz", tmp_path / "stats.npz")
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    for row in manifest["sequences"]:
        np.savez(tmp_path / row["file"], controlnet=np.zeros((3, 136), np.float32))
    with pytest.raises(InputError, match=r"\.npz: lacks the arrays controlnet_output, pair_valid"):
        train_network(tmp_path, tmp_path / "c.safetensors", "controlnet", config=SMALL)


# ---- losses and steps ------------------------------------------------------------------------------
@pytest.mark.parametrize("network", NETWORKS)
def test_one_training_step_lowers_the_loss_of_each_network(features, network):
    folder = open_features(features, SMALL)
    config = with_dropout(SMALL, 0.0)
    model = _model(network, folder, config)
    settings = TrainSettings.paper(network)
    samples = load_samples(folder, network, "train", config, settings)
    batch = next(iter(Batches(samples, 8)))
    optimiser = torch.optim.Adam(model.parameters(), lr=settings.lr)
    before = _fixed_loss(model, batch)
    train_step(model, batch, optimiser, teacher_forcing=1.0)
    after = _fixed_loss(model, batch)
    assert after < before, (before, after)


def test_the_contactnet_reconstruction_counts_only_the_hands_with_a_contact(features):
    folder = open_features(features, SMALL)
    model = _model("contactnet", folder).eval()
    samples = load_samples(folder, "contactnet", "train", SMALL, TrainSettings.paper("contactnet"))
    batch = samples.take(torch.arange(len(samples)))
    noise = torch.zeros(len(samples), SMALL.contactnet.latent_size)
    out = model(model.normalise_input(batch["x"]), model.normalise_output(batch["y"]), noise=noise)
    error = (out.reconstruction - model.normalise_output(batch["y"])).pow(2)
    right_only = {**batch, "mask": torch.tensor([[1.0, 1, 1, 0, 0, 0]]).expand(len(samples), 6)}
    assert torch.allclose(contactnet_losses(model, right_only, noise=noise)["reconstruction"],
                          error[:, :3].sum(dim=-1).mean())
    nothing = {**batch, "mask": torch.zeros(len(samples), 6)}
    assert float(contactnet_losses(model, nothing, noise=noise)["reconstruction"].detach()) == 0.0


# ---- runs ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("network", NETWORKS)
def test_one_cli_epoch_writes_the_checkpoint_log_and_plot_and_model_info_reads_it(features, tmp_path, capsys,
                                                                                  network):
    out = tmp_path / f"{network}.safetensors"
    code = cli.main(["train", network, "--data", str(features), "--out", str(out), "--epochs", "1", "--small",
                     "--device", "cpu", "--seed", "4"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    summary = json.loads(captured.out.strip().splitlines()[-1])
    assert summary["epochs"] == 1 and summary["finished"] and summary["checkpoint"] == str(out)
    assert summary["samples_per_s"] > 0 and np.isfinite(summary["final_train_loss"])
    assert np.isfinite(summary["final_val_loss"])
    log = json.loads((tmp_path / f"{network}.log.json").read_text())
    assert [e["epoch"] for e in log["epochs"]] == [1] and log["settings"]["lr"] == TrainSettings.paper(network).lr
    assert (tmp_path / f"{network}.loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    ckpt = load_checkpoint(out)
    assert list(ckpt.networks) == [network] and ckpt.training.epoch == 1 and ckpt.provenance.train_sequences == 2
    stats = np.load(features / "stats.npz")
    key = {"contactnet": "contactnet_input", "controlnet": "controlnet_input", "posenet": "posenet_input"}[network]
    assert torch.equal(ckpt.networks[network].input_std, torch.from_numpy(stats[f"{key}_std"]))
    assert cli.main(["model", "info", str(out)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert list(info["networks"]) == [network] and info["resumable"] and info["training"]["epoch"] == 1


@pytest.mark.parametrize("network", NETWORKS)
def test_resuming_after_epoch_one_of_two_equals_two_epochs_straight_bit_for_bit(features, tmp_path, capsys,
                                                                                 network):
    common = ["train", network, "--data", str(features), "--device", "cpu"]
    straight, half, resumed = (tmp_path / f"{n}.safetensors" for n in ("straight", "half", "resumed"))
    assert cli.main([*common, "--out", str(straight), "--epochs", "2", "--small", "--seed", "9"]) == 0
    assert cli.main([*common, "--out", str(half), "--epochs", "2", "--small", "--seed", "9", "--stop-after", "1"]) == 0
    assert load_checkpoint(half).training.epoch == 1
    assert load_checkpoint(half).training.settings == replace(TrainSettings.paper(network), epochs=2).to_dict()
    torch.manual_seed(12345)  # as a new process would have it: the run's RNG state must come from the checkpoint
    assert cli.main([*common, "--out", str(resumed), "--resume", str(half)]) == 0
    capsys.readouterr()
    a, b = load_checkpoint(straight), load_checkpoint(resumed)
    assert a.training.epoch == b.training.epoch == 2
    for key, value in a.networks[network].state_dict().items():
        assert torch.equal(value, b.networks[network].state_dict()[key]), key
    losses = [{k: v for k, v in e.items() if k != "seconds"} for e in a.training.loss_history]
    assert losses == [{k: v for k, v in e.items() if k != "seconds"} for e in b.training.loss_history]
    # and not trivially: the first epoch changed the weights, the second changed them again
    assert not torch.equal(load_checkpoint(half).networks[network].state_dict()[key], value)


def test_resume_refuses_options_that_would_change_the_run(tmp_path, capsys):
    code = cli.main(["train", "posenet", "--data", str(tmp_path), "--out", str(tmp_path / "o.safetensors"),
                     "--resume", str(tmp_path / "r.safetensors"), "--epochs", "5"])
    assert code == 2 and "--epochs" in capsys.readouterr().err


def test_lr_replaces_the_papers_initial_rate_and_is_kept_for_a_resume(features, tmp_path, capsys):
    out = tmp_path / "p.safetensors"
    assert cli.main(["train", "posenet", "--data", str(features), "--out", str(out), "--epochs", "2", "--small",
                     "--device", "cpu", "--lr", "3e-4", "--stop-after", "1"]) == 0
    log = json.loads((tmp_path / "p.log.json").read_text())
    assert log["settings"]["lr"] == 3e-4 and log["epochs"][0]["lr"] == 3e-4
    assert log["settings"]["final_lr"] == TrainSettings.paper("posenet").final_lr
    assert cli.main(["train", "posenet", "--data", str(features), "--out", str(out), "--resume", str(out)]) == 0
    assert load_checkpoint(out).training.settings["lr"] == 3e-4
    capsys.readouterr()
    code = cli.main(["train", "posenet", "--data", str(features), "--out", str(out), "--resume", str(out),
                     "--lr", "1e-3"])
    assert code == 2 and "--lr" in capsys.readouterr().err
    code = cli.main(["train", "posenet", "--data", str(features), "--out", str(tmp_path / "q.safetensors"),
                     "--small", "--lr", "1e-7"])
    assert code == 2 and "--lr" in capsys.readouterr().err


def test_the_teacher_forcing_logged_per_epoch_follows_the_schedule_and_the_feedback_switches(features, tmp_path):
    config = replace(SMALL, controlnet=replace(SMALL.controlnet, sampling_start_epoch=1, sampling_end_epoch=3))
    run = train_network(features, tmp_path / "c.safetensors", "controlnet", config=config, device="cpu",
                        settings=TrainSettings("controlnet", epochs=4, lr=1e-3, final_lr=5e-6))
    forcing = [e["teacher_forcing"] for e in run.history]
    assert forcing == [teacher_forcing_probability(e, config.controlnet) for e in range(4)] == [1.0, 1.0, 0.5, 0.0]
    fed_back = [e["train_fed_back"] for e in run.history]
    # every frame but a window's first can be fed back: 59 of 60 with teacher forcing 0
    assert fed_back[0] == fed_back[1] == 0.0 and fed_back[3] == pytest.approx(59 / 60)
    assert 0.3 < fed_back[2] < 0.7
    assert load_checkpoint(run.checkpoint).training.teacher_forcing == teacher_forcing_probability(4, config.controlnet)
    lrs = [e["lr"] for e in run.history]
    assert lrs[0] == 1e-3 and lrs == sorted(lrs, reverse=True) and lrs[-1] > 5e-6


def test_progress_writes_a_plain_line_every_interval_where_stderr_is_not_a_terminal():
    import io

    from jobs.train import _Progress

    now = [0.0]
    stream = io.StringIO()  # not a terminal: tqdm draws nothing there
    progress = _Progress("posenet", line_every_s=60.0, clock=lambda: now[0], stream=stream)
    progress.start(0, 2, 100)
    for _ in range(50):
        now[0] += 1.0  # one batch a second
        progress.step({"loss": 0.25})
    assert "batch" not in stream.getvalue()  # 50 s: no line yet
    for _ in range(20):
        now[0] += 1.0
        progress.step({"loss": 0.125})
    lines = stream.getvalue().splitlines()
    assert len(lines) == 1
    assert lines[0] == "posenet: epoch 1/2, batch 60 of 200, 1.00 batches/s, loss 0.125, ETA 2.3 min"
    progress.close()


def test_init_fine_tunes_from_a_checkpoints_weights_as_a_new_run(features, tmp_path, capsys):
    common = ["train", "posenet", "--data", str(features), "--device", "cpu"]
    first, tuned, fresh = (tmp_path / f"{n}.safetensors" for n in ("first", "tuned", "fresh"))
    assert cli.main([*common, "--out", str(first), "--epochs", "3", "--small", "--seed", "4", "--lr", "1e-3"]) == 0
    assert cli.main([*common, "--out", str(tuned), "--init", str(first), "--epochs", "1", "--seed", "5",
                     "--lr", "2e-4"]) == 0
    assert cli.main([*common, "--out", str(fresh), "--epochs", "1", "--small", "--seed", "5", "--lr", "2e-4"]) == 0
    capsys.readouterr()
    start, a, b = (load_checkpoint(p) for p in (first, tuned, fresh))
    assert a.config.posenet == SMALL.posenet  # the sizes came from the checkpoint, not the paper's default
    assert a.training.epoch == 1 and a.training.settings["lr"] == 2e-4 and a.training.seed == 5
    # it starts where the first run ended, not from new weights: its first epoch is as good as the first run's last
    assert a.training.loss_history[0]["train_loss"] < b.training.loss_history[0]["train_loss"]
    assert a.training.loss_history[0]["train_loss"] < 1.5 * start.training.loss_history[-1]["train_loss"]
    changed = [k for k, v in start.networks["posenet"].state_dict().items()
               if not torch.equal(v, a.networks["posenet"].state_dict()[k])]
    assert changed  # and it trained on
    log = json.loads((tmp_path / "tuned.log.json").read_text())
    assert log["initialised_from"] == str(first)
    # the start's run stays on record, in the checkpoint and in a packed file made from it
    start_run = a.training.initialised_from
    assert start_run.checkpoint_sha256 == file_sha256(first) and start_run.training.epoch == 3
    assert start_run.training.loss_history == start.training.loss_history
    packed = tmp_path / "packed.safetensors"
    assert cli.main(["model", "pack", "--posenet", str(tuned), "--out", str(packed)]) == 0
    capsys.readouterr()
    assert load_checkpoint(packed).runs["posenet"].training.initialised_from == start_run
    assert cli.main(["model", "info", str(packed)]) == 0
    shown = json.loads(capsys.readouterr().out)["networks"]["posenet"]["training"]
    assert shown["epoch"] == 1 and shown["initialised_from"]["epoch"] == 3
    assert shown["initialised_from"]["checkpoint_sha256"] == file_sha256(first)
    # a fine-tune stopped and resumed keeps its start in the checkpoint and in the log
    half = tmp_path / "half.safetensors"
    assert cli.main([*common, "--out", str(half), "--init", str(first), "--epochs", "2", "--stop-after", "1"]) == 0
    assert cli.main([*common, "--out", str(half), "--resume", str(half)]) == 0
    capsys.readouterr()
    assert load_checkpoint(half).training.initialised_from == start_run
    assert json.loads((tmp_path / "half.log.json").read_text())["initialised_from_sha256"] == file_sha256(first)
    code = cli.main([*common, "--out", str(tmp_path / "o.safetensors"), "--init", str(first), "--phases", "ramp"])
    assert code == 2 and "--phases" in capsys.readouterr().err


def test_init_refuses_other_sizes_and_a_resume_and_keeps_its_normalisation_on_other_data(features, tmp_path,
                                                                                         capsys):
    common = ["train", "posenet", "--data", str(features), "--device", "cpu"]
    first = tmp_path / "first.safetensors"
    assert cli.main([*common, "--out", str(first), "--epochs", "1", "--small"]) == 0
    capsys.readouterr()
    code = cli.main([*common, "--out", str(tmp_path / "o.safetensors"), "--init", str(first), "--preset", "compact"])
    assert code == 2 and "same sizes" in capsys.readouterr().err
    code = cli.main([*common, "--out", str(tmp_path / "o.safetensors"), "--init", str(first), "--resume", str(first)])
    assert code == 2 and "--init" in capsys.readouterr().err
    # other data: its own statistics are not used, the weights keep seeing inputs scaled as they learnt
    other = tmp_path / "other"
    shutil.copytree(features, other)
    stats = dict(np.load(other / "stats.npz"))
    stats["posenet_input_mean"] = stats["posenet_input_mean"] + 0.5
    np.savez(other / "stats.npz", **stats)
    tuned = tmp_path / "tuned.safetensors"
    assert cli.main(["train", "posenet", "--data", str(other), "--device", "cpu", "--out", str(tuned),
                     "--init", str(first), "--epochs", "1"]) == 0
    capsys.readouterr()
    start, after = load_checkpoint(first).networks["posenet"], load_checkpoint(tuned).networks["posenet"]
    for name, value in start.named_buffers():
        assert torch.equal(value, dict(after.named_buffers())[name]), name
    assert not torch.allclose(after.input_mean, torch.as_tensor(stats["posenet_input_mean"], dtype=torch.float32))


def test_the_command_lines_presets_are_the_ones_jobs_train_knows():
    # cli.py writes the names out so that building the parser imports no torch; they must not drift
    from jobs.train import PRESETS

    parser = cli.build_parser()
    train = next(a for a in parser._subparsers._group_actions[0].choices["train"]._actions if a.dest == "preset")
    assert tuple(train.choices) == tuple(PRESETS)

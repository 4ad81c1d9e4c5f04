"""Checkpoints of the COUCH networks (synth.checkpoint) and `model info` (jobs.model)."""
from __future__ import annotations

import json
import os
import random

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

import cli
import jobs.model
from core.errors import InputError, UsageError
from core.files import file_sha256
from synth.checkpoint import (
    FORMAT,
    METADATA_KEY,
    DatasetProvenance,
    NetworkRun,
    TrainingState,
    load_checkpoint,
    pack_networks,
    save_checkpoint,
)
from synth.networks import (
    ContactNetConfig,
    ControlNetConfig,
    CouchConfig,
    PoseNetConfig,
    build_networks,
    parameter_count,
)

TINY = CouchConfig(
    ContactNetConfig(condition_hidden=(8,), posterior_hidden=(8,), decoder_hidden=(8,), latent_size=2, dropout=0.2),
    ControlNetConfig(pose_hidden=(8,), control_hidden=(8,), lstm_hidden=8, lstm_layers=2),
    PoseNetConfig(encoder_jt=(4,), encoder_g=(4,), encoder_e=(4,), encoder_i=(4,), encoder_c=(4,),
                  gating_hidden=(4,), expert_hidden=(8,), experts=2),
)
PROVENANCE = DatasetProvenance("sim.interactions", TINY.layouts().version, "ab" * 32, 9, 3, 1234)


def _networks(seed: int = 0):
    nets = build_networks(TINY, seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    c = nets.contactnet
    c.set_normalisation(torch.randn(c.in_size, generator=g), torch.rand(c.in_size, generator=g) + 0.5,
                        torch.randn(c.out_size, generator=g), torch.rand(c.out_size, generator=g) + 0.5)
    return nets


def _tensors_and_header(path):
    with safe_open(str(path), framework="pt") as handle:
        names = handle.keys()
        return {k: handle.get_tensor(k) for k in names}, handle.metadata()


def _rewrite(path, *, tensors=None, meta=None):
    """Rewrite a checkpoint file with its tensors and/or its metadata JSON edited."""
    old_tensors, header = _tensors_and_header(path)
    checkpoint = json.loads(header[METADATA_KEY])
    new_tensors = tensors(old_tensors) if tensors else old_tensors
    if meta:
        meta(checkpoint)
    save_file(new_tensors, str(path), metadata={METADATA_KEY: json.dumps(checkpoint)})


# ---- round trips ---------------------------------------------------------------------------------
def test_round_trip_keeps_every_tensor_and_the_metadata_bit_for_bit(tmp_path):
    nets = _networks()
    training = TrainingState(epoch=2, epochs=5, seed=7, loss_history=({"train": 0.5, "test": 0.75},
                                                                      {"train": 0.1 + 0.2, "test": 1 / 3}),
                             elapsed_s=12.25, teacher_forcing=0.8,
                             settings={"network": "posenet", "epochs": 5, "batch_size": 32, "lr": 1e-4,
                                       "final_lr": None, "window_stride": 60})
    first = save_checkpoint(tmp_path / "a.safetensors", nets, config=TINY, training=training, provenance=PROVENANCE)
    ckpt = load_checkpoint(first)
    assert ckpt.config == TINY and ckpt.training == training and ckpt.provenance == PROVENANCE
    assert ckpt.layout_version == TINY.layouts().version and ckpt.dtype == "float32"
    for name, module in ckpt.networks.items():
        original = getattr(nets, name).state_dict()
        loaded = module.state_dict()
        assert original.keys() == loaded.keys()
        for key in original:
            assert loaded[key].dtype == torch.float32
            assert torch.equal(original[key], loaded[key]), f"{name}/{key}"
    # saving what was loaded (the same RNG state put back) writes the same bytes, metadata included
    ckpt.restore(rng=True)
    second = save_checkpoint(tmp_path / "b.safetensors", ckpt.networks, config=ckpt.config, training=ckpt.training,
                             provenance=ckpt.provenance)
    assert first.read_bytes() == second.read_bytes()


def test_float16_storage_rounds_parameters_to_half_and_keeps_statistics_in_float32(tmp_path):
    nets = _networks()
    path = save_checkpoint(tmp_path / "half.safetensors", nets, config=TINY, dtype="float16")
    stored, _ = _tensors_and_header(path)
    assert stored["posenet/experts.layers.0.weight"].dtype == torch.float16
    assert stored["contactnet/input_std"].dtype == torch.float32
    ckpt = load_checkpoint(path)
    for name, module in ckpt.networks.items():
        original = getattr(nets, name)
        buffers = {k for k, _ in original.named_buffers()}
        for key, value in original.state_dict().items():
            loaded = module.state_dict()[key]
            assert loaded.dtype == torch.float32
            expected = value if key in buffers else value.half().float()
            assert torch.equal(loaded, expected), f"{name}/{key}"


# ---- resuming ------------------------------------------------------------------------------------
def _adam_step(net, optimiser, scheduler, generator):
    """One training step whose data, dropout masks and VAE noise come from the RNGs."""
    condition = torch.randn(4, net.in_size, generator=generator)
    target = torch.randn(4, net.out_size)
    optimiser.zero_grad()
    net.loss(condition, target).total.backward()
    optimiser.step()
    scheduler.step()


def _optimiser(net):
    optimiser = torch.optim.Adam(net.parameters(), lr=1e-2, betas=(0.8, 0.95))
    return optimiser, torch.optim.lr_scheduler.StepLR(optimiser, step_size=1, gamma=0.5)


def test_resumed_adam_step_equals_the_uninterrupted_step_bit_for_bit(tmp_path):
    torch.manual_seed(3)
    net = _networks().contactnet.train()
    optimiser, scheduler = _optimiser(net)
    generator = torch.Generator().manual_seed(11)
    for _ in range(2):
        _adam_step(net, optimiser, scheduler, generator)
    path = save_checkpoint(tmp_path / "run.safetensors", {"contactnet": net}, config=TINY,
                           optimisers={"contactnet": optimiser}, schedulers={"contactnet": scheduler},
                           training=TrainingState(2, 4, 3), generators={"data": generator})
    _adam_step(net, optimiser, scheduler, generator)
    uninterrupted = {k: v.clone() for k, v in net.state_dict().items()}

    torch.manual_seed(999)  # a new process: other RNG states, fresh objects
    ckpt = load_checkpoint(path)
    resumed = ckpt.networks["contactnet"].train()
    optimiser2, scheduler2 = _optimiser(resumed)
    fresh_generator = torch.Generator()
    ckpt.restore(optimisers={"contactnet": optimiser2}, schedulers={"contactnet": scheduler2}, rng=True,
                 generators={"data": fresh_generator})
    assert scheduler2.get_last_lr() == [2 * lr for lr in scheduler.get_last_lr()]  # one step behind
    assert optimiser2.param_groups[0]["betas"] == (0.8, 0.95)
    _adam_step(resumed, optimiser2, scheduler2, fresh_generator)
    for key, value in resumed.state_dict().items():
        assert torch.equal(value, uninterrupted[key]), key

    # without the optimiser state the same step lands elsewhere: the check above can fail
    ckpt = load_checkpoint(path)
    other = ckpt.networks["contactnet"].train()
    optimiser3, scheduler3 = _optimiser(other)
    ckpt.restore(rng=True, generators={"data": fresh_generator})
    _adam_step(other, optimiser3, scheduler3, fresh_generator)
    assert not torch.equal(other.state_dict()["decoder.layers.0.weight"], uninterrupted["decoder.layers.0.weight"])


def test_python_and_numpy_random_states_are_restored(tmp_path):
    random.seed(5)
    np.random.seed(5)
    path = save_checkpoint(tmp_path / "r.safetensors", {"posenet": _networks().posenet}, config=TINY,
                           training=TrainingState(0, 1, None))
    expected = (random.random(), np.random.standard_normal(3))
    random.seed(6)
    np.random.seed(6)
    load_checkpoint(path).restore(rng=True)
    assert random.random() == expected[0]
    assert np.array_equal(np.random.standard_normal(3), expected[1])


# ---- refusals ------------------------------------------------------------------------------------
def test_random_bytes_are_refused_as_not_a_safetensors_file(tmp_path):
    path = tmp_path / "noise.safetensors"
    path.write_bytes(os.urandom(4096))
    with pytest.raises(InputError, match=r"noise\.safetensors: not a COUCH checkpoint: not a readable safetensors"):
        load_checkpoint(path)


def test_someone_elses_safetensors_file_is_refused_as_not_ours(tmp_path):
    path = tmp_path / "other.safetensors"
    save_file({"weight": torch.zeros(3, 3)}, str(path), metadata={"format": "pt"})
    with pytest.raises(InputError, match=r"other\.safetensors: not a COUCH checkpoint \(a safetensors file without"):
        load_checkpoint(path)
    save_file({"weight": torch.zeros(3, 3)}, str(path), metadata={METADATA_KEY: json.dumps({"format": "x-2"})})
    with pytest.raises(InputError, match="not a COUCH checkpoint \\(format 'x-2'; this code reads couch-checkpoint-2"):
        load_checkpoint(path)


def test_another_layout_version_is_refused_naming_both_and_asking_for_a_rebuild(tmp_path):
    path = save_checkpoint(tmp_path / "c.safetensors", _networks(), config=TINY)
    _rewrite(path, meta=lambda m: m.update(layout_version="couch-layout-0-starke"))
    with pytest.raises(InputError) as error:
        load_checkpoint(path)
    message = str(error.value)
    assert "c.safetensors" in message and "couch-layout-0-starke" in message
    assert TINY.layouts().version in message and "rebuild the features" in message and "retrain" in message


def test_another_layout_fingerprint_is_refused(tmp_path):
    path = save_checkpoint(tmp_path / "c.safetensors", _networks(), config=TINY)
    _rewrite(path, meta=lambda m: m.update(layout_fingerprint="0" * 64))
    with pytest.raises(InputError, match="fingerprint 000000000000.*rebuild the features"):
        load_checkpoint(path)


def test_a_missing_tensor_is_refused_naming_it(tmp_path):
    path = save_checkpoint(tmp_path / "c.safetensors", _networks(), config=TINY)
    _rewrite(path, tensors=lambda t: {k: v for k, v in t.items() if k != "posenet/gating_std"})
    with pytest.raises(InputError, match="tensors missing posenet/gating_std, unexpected none"):
        load_checkpoint(path)


def test_an_extra_tensor_is_refused_naming_it(tmp_path):
    path = save_checkpoint(tmp_path / "c.safetensors", _networks(), config=TINY)
    _rewrite(path, tensors=lambda t: {**t, "posenet/surprise": torch.zeros(2)})
    with pytest.raises(InputError, match="unexpected posenet/surprise"):
        load_checkpoint(path)


def test_a_tensor_of_another_shape_is_refused(tmp_path):
    path = save_checkpoint(tmp_path / "c.safetensors", {"controlnet": _networks().controlnet}, config=TINY)
    _rewrite(path, meta=lambda m: m["config"]["controlnet"].update(lstm_hidden=9))
    with pytest.raises(InputError, match=r"tensor controlnet/lstm\.\S+ has shape \(32, \d+\), the config builds"):
        load_checkpoint(path)


def test_a_config_that_does_not_parse_is_refused(tmp_path):
    path = save_checkpoint(tmp_path / "c.safetensors", _networks(), config=TINY)
    _rewrite(path, meta=lambda m: m["config"]["posenet"].pop("experts"))
    with pytest.raises(InputError, match=r"c\.safetensors: its config does not parse: .*lacks \['experts'\]"):
        load_checkpoint(path)


def test_stats_hash_of_a_file_is_its_sha256(tmp_path):
    path = tmp_path / "stats.npz"
    path.write_bytes(b"abc")
    assert file_sha256(path) == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"


# ---- model info ----------------------------------------------------------------------------------
def test_model_info_prints_every_network_its_sizes_layout_and_training(tmp_path, capsys):
    nets = _networks()
    path = save_checkpoint(tmp_path / "m.safetensors", nets, config=TINY, provenance=PROVENANCE,
                           training=TrainingState(3, 3, 1, ({"train": 0.25},), elapsed_s=61.5))
    assert cli.main(["model", "info", str(path)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["format"] == FORMAT and info["layout_version"] == "couch-layout-1-starke"
    assert info["training_data"] == PROVENANCE.to_dict()
    assert (info["training"]["epochs"], info["training"]["elapsed_s"], info["training"]["last_losses"]) == \
        (3, 61.5, {"train": 0.25})
    networks = info["networks"]
    assert set(networks) == {"contactnet", "controlnet", "posenet"}
    assert networks["contactnet"]["latent_size"] == 2
    assert networks["controlnet"]["lstm"] == {"layers": 2, "hidden_size": 8}
    assert networks["posenet"]["experts"] == 2
    for name, entry in networks.items():
        assert entry["parameters"] == parameter_count(getattr(nets, name))
        assert all({"name", "in_size", "out_size", "activation"} <= set(row) for row in entry["layers"])
    first, = (row for row in networks["posenet"]["layers"] if row["name"] == "encoders.JT.0")
    jt = nets.posenet.encoder_slices["JT"]
    assert (first["in_size"], first["out_size"], first["activation"]) == (jt.stop - jt.start, 4, "elu")
    assert info["parameters"] == sum(parameter_count(getattr(nets, n)) for n in networks)


def test_model_info_without_a_shipped_model_says_so_and_exits_2(tmp_path, monkeypatch, capsys):
    absent = tmp_path / "models" / "couch-default.safetensors"
    monkeypatch.setattr(jobs.model, "SHIPPED_MODEL", absent)
    assert cli.main(["model", "info"]) == 2
    err = capsys.readouterr().err
    assert "no shipped model" in err and str(absent) in err


def test_shipped_model_path_is_the_data_models_file():
    assert jobs.model.SHIPPED_MODEL == cli.ROOT / "data" / "models" / "couch-default.safetensors"


# ---- model pack ----------------------------------------------------------------------------------
def _run_file(tmp_path, name, seed, epochs, source):
    nets = _networks(seed)
    provenance = DatasetProvenance(source, TINY.layouts().version, f"{seed:02d}" * 32, 9, 3, 1234)
    training = TrainingState(epochs, epochs, seed, tuple({"train_loss": 1.0 / (e + 1)} for e in range(epochs)),
                             elapsed_s=10.0 * epochs, settings={"network": name, "epochs": epochs})
    path = save_checkpoint(tmp_path / f"{name}.safetensors", {name: getattr(nets, name)}, config=TINY,
                           training=training, provenance=provenance)
    return path, nets, training, provenance


def test_pack_joins_three_runs_in_half_precision_recording_each_run(tmp_path, capsys):
    files = {name: _run_file(tmp_path, name, seed, epochs, f"data {name}")
             for name, seed, epochs in (("contactnet", 1, 4), ("controlnet", 2, 3), ("posenet", 3, 2))}
    out = tmp_path / "shipped.safetensors"
    args = ["model", "pack", "--out", str(out)]
    for name, (path, *_rest) in files.items():
        args += [f"--{name}", str(path)]
    assert cli.main(args) == 0
    assert json.loads(capsys.readouterr().out)["networks"] == ["contactnet", "controlnet", "posenet"]
    packed = load_checkpoint(out)
    assert packed.dtype == "float16" and packed.training is None and packed.metadata["optimisers"] == {}
    for name, (path, nets, training, provenance) in files.items():
        assert packed.runs[name] == NetworkRun(training, provenance, file_sha256(path))
        for key, value in getattr(nets, name).state_dict().items():
            stored = packed.networks[name].state_dict()[key]
            if key.endswith(("_mean", "_std")):
                assert torch.equal(stored, value), key  # the statistics stay float32
            else:
                assert torch.equal(stored, value.half().float()), key
    # a packed file passes its runs on, and model info shows each network's own
    again = pack_networks({"posenet": out}, tmp_path / "again.safetensors", dtype="float32")
    assert load_checkpoint(again).runs == {"posenet": packed.runs["posenet"]}
    assert cli.main(["model", "info", str(out)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["networks"]["controlnet"]["training"]["epoch"] == 3
    assert info["networks"]["posenet"]["training"]["data"]["source"] == "data posenet"


def test_pack_refuses_a_file_without_a_run_of_the_network_and_other_layouts(tmp_path, capsys):
    bare = save_checkpoint(tmp_path / "bare.safetensors", _networks(), config=TINY)
    with pytest.raises(InputError, match="holds no training run of posenet"):
        pack_networks({"posenet": bare}, tmp_path / "x.safetensors")
    ramp = CouchConfig(TINY.contactnet, TINY.controlnet, TINY.posenet, phases="ramp")
    nets = build_networks(ramp, seed=0)
    other = save_checkpoint(tmp_path / "ramp.safetensors", {"posenet": nets.posenet}, config=ramp,
                            training=TrainingState(1, 1, 0))
    path, *_ = _run_file(tmp_path, "controlnet", 1, 1, "d")
    with pytest.raises(InputError, match="must share the feature layout"):
        pack_networks({"controlnet": path, "posenet": other}, tmp_path / "x.safetensors")
    assert cli.main(["model", "pack", "--out", str(tmp_path / "y.safetensors")]) == 2
    assert "at least one of --contactnet" in capsys.readouterr().err


# ---- the shipped model ---------------------------------------------------------------------------
def test_the_shipped_model_holds_the_three_compact_networks_in_half_precision_within_16_mb():
    # the compact preset (the paper's structure, sized to train and run on a CPU: README, "The shipped
    # model"), not the smoke-test size
    path = jobs.model.SHIPPED_MODEL
    assert path.stat().st_size <= 16e6
    ckpt = load_checkpoint(path)
    compact = CouchConfig.compact()
    assert set(ckpt.networks) == {"contactnet", "controlnet", "posenet"} and ckpt.dtype == "float16"
    assert ckpt.layout_version == compact.layouts().version
    for name in ckpt.networks:
        assert getattr(ckpt.config, name) == getattr(compact, name), name
        run = ckpt.runs[name]
        assert run.training.epoch >= 1 and run.provenance is not None and run.training.settings["network"] == name
    assert sum(parameter_count(m) for m in ckpt.networks.values()) == 1_951_826 + 1_121_350 + 3_082_838


def test_model_info_without_a_path_describes_the_shipped_model(capsys):
    assert cli.main(["model", "info"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["checkpoint"] == str(jobs.model.SHIPPED_MODEL) and info["dtype"] == "float16"
    assert all(info["networks"][n]["training"]["epoch"] >= 1 for n in ("contactnet", "controlnet", "posenet"))


def test_a_training_state_without_the_fine_tune_record_reads_as_a_run_from_new_weights_and_others_stay_required():
    from synth.checkpoint import TrainingState

    written = TrainingState(2, 3, 0, ({"loss": 1.0},), 1.0).to_dict()
    assert "initialised_from" not in written  # files of runs from new weights read in code from before the field
    assert TrainingState.from_dict(written).initialised_from is None
    del written["loss_history"]
    with pytest.raises(UsageError, match="loss_history"):
        TrainingState.from_dict(written)

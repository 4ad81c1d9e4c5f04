"""The COUCH networks (synth.networks) against the supplementary's section 2 and couch.md.

Sizes are checked twice: from the configs, and from the built modules against numbers written
out here from the paper text (the I encoder 2048 -> 512 -> 512 -> 512, a latent of 6, an LSTM of
2 x 512, 10 experts) and from couch.md for the published code. Parameter counts are recounted by
hand from those sizes. The training checks (one Adam step, overfitting) use small configs where
the paper's sizes would take too long on a CPU.
"""
from __future__ import annotations

import json
import math
from dataclasses import replace
from itertools import pairwise

import pytest
import torch

from core.errors import UsageError
from synth.layout import couch_layouts
from synth.networks import (
    ContactNet,
    ContactNetConfig,
    ControlNet,
    ControlNetConfig,
    CouchConfig,
    ExpertLinear,
    PoseNet,
    PoseNetConfig,
    build_networks,
    describe,
    feature_statistics,
    layer_table,
    parameter_count,
    scheduled_rollout,
    teacher_forcing_probability,
    with_dropout,
)


def linear(i: int, o: int) -> int:
    return i * o + o


def lstm(i: int, h: int) -> int:
    return 4 * h * (i + h) + 8 * h  # four gates, input and recurrent weights, torch's two biases


def chain(sizes) -> int:
    return sum(linear(a, b) for a, b in pairwise(sizes))


def sizes_of(table, prefix: str) -> list[tuple[int, int]]:
    return [(r["in_size"], r["out_size"]) for r in table if r["name"].startswith(prefix + ".")]


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def paper():
    return build_networks(CouchConfig.paper(), seed=0)


@pytest.fixture(scope="module")
def published():
    return build_networks(CouchConfig.published_code(), seed=0)


# ---- sizes ---------------------------------------------------------------------------------------
def test_paper_configs_hold_the_supplementary_numbers():
    c = CouchConfig.paper()
    assert c.phases == "starke"
    assert c.contactnet.condition_hidden == (512, 512, 64)
    assert (c.contactnet.latent_size, c.contactnet.kl_weight) == (6, 0.1)
    assert c.controlnet.pose_hidden == c.controlnet.control_hidden == (128, 128)
    assert (c.controlnet.lstm_layers, c.controlnet.lstm_hidden, c.controlnet.sequence_frames) == (2, 512, 60)
    p = c.posenet
    assert [p.encoder(n) for n in ("C", "JT", "G", "I", "E")] == [
        (128, 128, 128), (512, 512, 512), (128, 128, 128), (512, 512, 512), (256, 256, 256)]
    # "three-layer fully-connected networks, with hidden dimensions of 128 and 512"
    assert (p.gating_hidden, p.expert_hidden, p.experts) == ((128, 128), (512, 512), 10)


def test_paper_contactnet_layers_match_the_paper_text(paper):
    table = layer_table(paper.contactnet)
    assert sizes_of(table, "condition_encoder") == [(2048, 512), (512, 512), (512, 64)]
    assert sizes_of(table, "posterior")[0] == (6 + 64, 512)
    assert sizes_of(table, "posterior")[-1] == (512, 2 * 6)  # mu and log variance of a latent of 6
    assert sizes_of(table, "decoder") == [(6 + 64, 512), (512, 512), (512, 6)]


def test_paper_controlnet_layers_match_the_paper_text(paper):
    table = layer_table(paper.controlnet)
    assert sizes_of(table, "pose_encoder") == [(66, 128), (128, 128)]
    assert sizes_of(table, "control_encoder") == [(42 + 28, 128), (128, 128)]
    assert sizes_of(table, "lstm") == [(256, 512), (512, 512)]
    assert (paper.controlnet.lstm.num_layers, paper.controlnet.lstm.hidden_size) == (2, 512)
    assert sizes_of(table, "head") == [(512, 70)]


def test_paper_posenet_layers_match_the_paper_text(paper):
    table = layer_table(paper.posenet)
    assert sizes_of(table, "encoders.I") == [(2048, 512), (512, 512), (512, 512)]
    assert sizes_of(table, "encoders.JT") == [(264 + 91, 512), (512, 512), (512, 512)]
    assert sizes_of(table, "encoders.G") == [(117, 128), (128, 128), (128, 128)]
    assert sizes_of(table, "encoders.E") == [(2034, 256), (256, 256), (256, 256)]
    assert sizes_of(table, "encoders.C") == [(130, 128), (128, 128), (128, 128)]
    assert sizes_of(table, "gating") == [(442, 128), (128, 128), (128, 10)]
    assert sizes_of(table, "experts") == [(1536, 512), (512, 512), (512, 536)]
    assert {r["experts"] for r in table if r["kind"] == "experts"} == {10}
    assert {r["activation"] for r in table if r["name"].startswith("encoders.")} == {"elu"}
    assert [r["activation"] for r in table if r["name"].startswith("experts.")] == ["elu", "elu", None]


def test_parameter_counts_equal_a_hand_count_of_the_paper_sizes(paper):
    contact = chain([2048, 512, 512, 64]) + chain([70, 512, 512, 12]) + chain([70, 512, 512, 6])
    control = chain([66, 128, 128]) + chain([70, 128, 128]) + lstm(256, 512) + lstm(512, 512) + linear(512, 70)
    encoders = (chain([355, 512, 512, 512]) + chain([117, 128, 128, 128]) + chain([2034, 256, 256, 256])
                + chain([2048, 512, 512, 512]) + chain([130, 128, 128, 128]))
    pose = encoders + chain([442, 128, 128, 10]) + 10 * chain([1536, 512, 512, 536])
    assert parameter_count(paper.contactnet) == contact
    assert parameter_count(paper.controlnet) == control
    assert parameter_count(paper.posenet) == pose
    # the figures synth/networks.py documents
    assert (contact, control, pose, contact + control + pose) == (1_951_826, 3_764_806, 16_352_634, 22_069_266)


def test_compact_preset_keeps_the_paper_structure_with_a_cpu_sized_posenet():
    c = CouchConfig.compact()
    paper = CouchConfig.paper()
    assert (c.phases, c.contactnet) == (paper.phases, paper.contactnet)
    assert c.controlnet == replace(paper.controlnet, lstm_hidden=CouchConfig.published_code().controlnet.lstm_hidden)
    assert (c.posenet.activation, c.posenet.dropout) == (paper.posenet.activation, paper.posenet.dropout)
    table = layer_table(PoseNet(c.posenet, c.layouts()))
    assert sizes_of(table, "encoders.JT") == [(355, 256), (256, 256), (256, 256)]
    assert sizes_of(table, "encoders.I") == [(2048, 128), (128, 128), (128, 128)]
    assert sizes_of(table, "encoders.E") == [(2034, 128), (128, 128), (128, 128)]
    assert sizes_of(table, "experts") == [(640, 256), (256, 256), (256, 536)]
    assert sizes_of(table, "gating") == [(442, 64), (64, 64), (64, 6)]
    # a hand count of those sizes, and the figures synth/networks.py and the README give
    encoders = (chain([355, 256, 256, 256]) + chain([117, 64, 64, 64]) + chain([2034, 128, 128, 128])
                + chain([2048, 128, 128, 128]) + chain([130, 64, 64, 64]))
    pose = encoders + chain([442, 64, 64, 6]) + 6 * chain([640, 256, 256, 536])
    control = chain([66, 128, 128]) + chain([70, 128, 128]) + lstm(256, 256) + lstm(256, 256) + linear(256, 70)
    assert parameter_count(PoseNet(c.posenet, c.layouts())) == pose == 3_082_838
    assert parameter_count(ControlNet(c.controlnet, c.layouts())) == control == 1_121_350


def test_published_preset_has_the_published_code_sizes(published):
    c = CouchConfig.published_code()
    assert c.phases == "ramp"
    assert (c.contactnet.latent_size, c.contactnet.kl_weight, c.contactnet.sample_std) == (16, 0.5, 2.0)
    assert c.controlnet.lstm_hidden == 256
    assert (c.posenet.activation, c.posenet.dropout) == ("elu", 0.3)
    table = layer_table(published.posenet)
    assert sizes_of(table, "encoders.JT") == [(355, 512), (512, 512)]
    assert sizes_of(table, "encoders.G") == [(117, 128), (128, 128)]
    assert sizes_of(table, "encoders.E") == [(2034, 512), (512, 512)]
    assert sizes_of(table, "encoders.I") == [(2048, 512), (512, 512)]
    assert sizes_of(table, "encoders.C") == [(104, 128), (128, 128)]
    assert sizes_of(table, "experts") == [(1792, 512), (512, 512), (512, 536)]
    assert sizes_of(table, "gating") == [(416, 512), (512, 512), (512, 10)]
    control = layer_table(published.controlnet)
    assert sizes_of(control, "lstm") == [(256, 256), (256, 256)]
    assert sizes_of(control, "pose_encoder")[0] == (66, 128) and sizes_of(control, "control_encoder")[0] == (56, 128)
    assert sizes_of(control, "head") == [(256, 56)]
    assert sizes_of(layer_table(published.contactnet), "decoder")[0] == (16 + 64, 512)
    total = (chain([2048, 512, 512, 64]) + chain([70, 512, 512, 32]) + chain([80, 512, 512, 6])
             + chain([66, 128, 128]) + chain([56, 128, 128]) + lstm(256, 256) + lstm(256, 256) + linear(256, 56)
             + chain([355, 512, 512]) + chain([117, 128, 128]) + chain([2034, 512, 512]) + chain([2048, 512, 512])
             + chain([104, 128, 128]) + chain([416, 512, 512, 10]) + 10 * chain([1792, 512, 512, 536]))
    assert sum(parameter_count(m) for m in (published.contactnet, published.controlnet, published.posenet)) == total
    assert total == 21_243_672


def test_describe_is_json_and_its_layers_add_up_to_the_module(paper):
    for module in (paper.contactnet, paper.controlnet, paper.posenet):
        info = json.loads(json.dumps(describe(module)))
        assert info["parameters"] == sum(p.numel() for p in module.parameters())
        assert sum(r["parameters"] for r in info["layers"]) == info["parameters"]
        assert info["layout_version"] == "couch-layout-1-starke"
        assert set(info["layers"][0]) == {"name", "kind", "in_size", "out_size", "activation", "dropout",
                                          "parameters", "experts"}
    with pytest.raises(UsageError, match="describes"):
        layer_table(torch.nn.Linear(2, 2))


# ---- forward passes ------------------------------------------------------------------------------
def test_forward_shapes_of_each_network_on_a_batch(paper):
    g = torch.Generator().manual_seed(1)
    b, t = 3, 5
    out = paper.contactnet(torch.randn(b, 2048, generator=g), torch.randn(b, 6, generator=g))
    assert out.reconstruction.shape == (b, 6) and out.mu.shape == out.logvar.shape == out.z.shape == (b, 6)
    assert paper.contactnet.sample(torch.randn(b, 2048, generator=g), generator=g).shape == (b, 6)
    control = paper.controlnet(torch.randn(b, t, 136, generator=g))
    assert control.prediction.shape == (b, t, 70)
    assert control.state[0].shape == control.state[1].shape == (2, b, 512)
    step = paper.controlnet.step(torch.randn(b, 136, generator=g), control.state)
    assert step.prediction.shape == (b, 70)
    paper.posenet.eval()
    pose = paper.posenet(torch.randn(b, 4684, generator=g), torch.randn(b, 442, generator=g))
    assert pose.prediction.shape == (b, 536) and pose.expert_weights.shape == (b, 10)
    assert torch.allclose(pose.expert_weights.sum(dim=-1), torch.ones(b)) and (pose.expert_weights > 0).all()


def test_posenet_dropout_acts_in_training_only(paper):
    net = paper.posenet
    g = torch.Generator().manual_seed(25)
    x, gating = torch.randn(2, 4684, generator=g), torch.randn(2, 442, generator=g)
    with torch.no_grad():
        net.train()
        a, b = net(x, gating).prediction, net(x, gating).prediction
        net.eval()
        c, d = net(x, gating).prediction, net(x, gating).prediction
    assert not torch.allclose(a, b) and torch.equal(c, d)


def test_features_of_the_wrong_size_are_refused(paper):
    with pytest.raises(UsageError, match="4684"):
        paper.posenet(torch.zeros(2, 4658), torch.zeros(2, 442))
    with pytest.raises(UsageError, match="442"):
        paper.posenet(torch.zeros(2, 4684), torch.zeros(2, 416))
    with pytest.raises(UsageError, match="136"):
        paper.controlnet(torch.zeros(2, 4, 122))
    with pytest.raises(UsageError, match="frames"):
        paper.controlnet(torch.zeros(2, 136))
    with pytest.raises(UsageError, match="2048"):
        paper.contactnet.sample(torch.zeros(2, 2047))
    with pytest.raises(UsageError, match="z must have shape"):
        paper.contactnet.sample(torch.zeros(2, 2048), torch.zeros(2, 5))


def test_controlnet_steps_frame_by_frame_equal_the_sequence_forward(paper):
    net = paper.controlnet
    x = torch.randn(2, 6, 136, generator=torch.Generator().manual_seed(2))
    whole = net(x)
    state, steps = None, []
    for t in range(x.shape[1]):
        out = net.step(x[:, t], state)
        state = out.state
        steps.append(out.prediction)
    assert torch.allclose(torch.stack(steps, dim=1), whole.prediction, atol=1e-5)
    assert torch.allclose(state[0], whole.state[0], atol=1e-5)


def test_controlnet_run_time_steps_without_gradients_equal_torchs_lstm_and_follow_weight_updates(paper):
    net = paper.controlnet.eval()
    x = torch.randn(3, 5, 136, generator=torch.Generator().manual_seed(21))
    with torch.no_grad():
        whole = net(x)  # torch's own nn.LSTM over the sequence
        state, steps = None, []
        for t in range(x.shape[1]):
            out = net.step(x[:, t], state)  # the packed cell
            state = out.state
            steps.append(out.prediction)
        torch.testing.assert_close(torch.stack(steps, dim=1), whole.prediction, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(state[1], whole.state[1], rtol=1e-5, atol=1e-5)
        net.lstm.weight_ih_l1.mul_(0.5)  # an in-place update: the packed copy must follow
        changed = net(x[:, :1]).prediction[:, 0]
        torch.testing.assert_close(net.step(x[:, 0]).prediction, changed, rtol=1e-5, atol=1e-5)
        assert not torch.allclose(changed, steps[0], atol=1e-4)
        h, c = state
        for bad in ((h, c[:, :1]), (h[:1], c[:1]), (h, c.double())):  # nn.LSTM refuses each; no broadcast
            with pytest.raises(UsageError, match="LSTM state"):
                net.step(x[:, 0], bad)


def test_expert_blending_equals_a_per_sample_sum_of_expert_weights():
    torch.manual_seed(3)
    config = PoseNetConfig(encoder_jt=(16,), encoder_g=(8,), encoder_e=(8,), encoder_i=(16,), encoder_c=(8,),
                           gating_hidden=(16,), expert_hidden=(24, 24), experts=4, dropout=0.0)
    net = PoseNet(config, couch_layouts()).eval()
    x, gating = torch.randn(5, 4684), torch.randn(5, 442)
    with torch.no_grad():
        out = net(x, gating)
        alpha, features = net.expert_weights(gating), net.encode(x)
        layers = net.experts.layers
        blended, mixed_outputs = [], []
        for b in range(x.shape[0]):
            h = features[b]
            for i, layer in enumerate(layers):
                weight = sum(alpha[b, k] * layer.weight[k] for k in range(4))
                bias = sum(alpha[b, k] * layer.bias[k] for k in range(4))
                h = h @ weight + bias
                h = torch.nn.functional.elu(h) if i < len(layers) - 1 else h
            blended.append(h)

            # the other reading, a mixture of whole experts' outputs, which MANN / NSM do not do
            outs = []
            for k in range(4):
                h = features[b]
                for i, layer in enumerate(layers):
                    h = h @ layer.weight[k] + layer.bias[k]
                    h = torch.nn.functional.elu(h) if i < len(layers) - 1 else h
                outs.append(alpha[b, k] * h)
            mixed_outputs.append(sum(outs))
    assert torch.allclose(out.prediction, torch.stack(blended), atol=1e-5)
    assert not torch.allclose(out.prediction, torch.stack(mixed_outputs), atol=1e-3)
    assert torch.allclose(out.expert_weights, alpha)


def test_expert_layer_without_gradients_equals_the_training_path_and_follows_weight_updates():
    torch.manual_seed(4)
    layer = ExpertLinear(6, 5, 3)
    x, alpha = torch.randn(4, 6), torch.softmax(torch.randn(4, 3), -1)
    trained = layer(x, alpha)
    with torch.no_grad():
        packed = layer(x, alpha)
    torch.testing.assert_close(packed, trained.detach(), rtol=1e-6, atol=1e-6)
    with torch.no_grad():
        layer.weight.add_(1.0)  # an optimiser step changes the weight in place: the packed copy must follow
        after = layer(x, alpha)
    torch.testing.assert_close(after, layer(x, alpha).detach(), rtol=1e-6, atol=1e-6)
    assert not torch.allclose(after, packed)
    layer.load_state_dict({k: torch.zeros_like(v) for k, v in layer.state_dict().items()})
    with torch.inference_mode():
        assert torch.count_nonzero(layer(x, alpha)) == 0  # a loaded state too


def test_contactnet_loss_is_reconstruction_plus_weighted_kl_of_the_posterior(paper):
    g = torch.Generator().manual_seed(4)
    condition, target, noise = torch.randn(4, 2048, generator=g), torch.randn(4, 6, generator=g), torch.randn(4, 6,
                                                                                                             generator=g)
    net = paper.contactnet.eval()
    out, loss = net(condition, target, noise=noise), net.loss(condition, target, noise=noise)
    posterior = torch.distributions.Normal(out.mu, torch.exp(0.5 * out.logvar))
    prior = torch.distributions.Normal(torch.zeros(6), torch.ones(6))
    kl = torch.distributions.kl_divergence(posterior, prior).sum(dim=-1).mean()
    assert torch.allclose(loss.kl, kl, atol=1e-5)
    assert torch.allclose(loss.reconstruction, ((out.reconstruction - target) ** 2).sum(dim=-1).mean())
    assert torch.allclose(loss.total, loss.reconstruction + 0.1 * kl, atol=1e-5)
    assert torch.allclose(out.z, out.mu + torch.exp(0.5 * out.logvar) * noise)


def test_contactnet_sample_draws_z_with_the_configured_spread(published):
    net = published.contactnet.eval()
    condition = torch.randn(3, 2048, generator=torch.Generator().manual_seed(5))
    drawn = net.sample(condition, generator=torch.Generator().manual_seed(6))
    z = torch.randn((3, 16), generator=torch.Generator().manual_seed(6)) * 2.0  # the code's N(0, 2^2)
    assert torch.allclose(drawn, net.sample(condition, z), atol=1e-6)
    assert not torch.allclose(drawn, net.sample(condition, z / 2.0), atol=1e-4)


# ---- training behaviour --------------------------------------------------------------------------
def _adam_step_lowers(loss_of, module: torch.nn.Module, lr: float) -> tuple[float, float]:
    optimiser = torch.optim.Adam(module.parameters(), lr=lr)
    before = loss_of()
    optimiser.zero_grad()
    before.backward()
    optimiser.step()
    with torch.no_grad():
        after = loss_of()
    return before.item(), after.item()


@pytest.fixture
def paper_without_dropout():
    """The paper's sizes without dropout, so that the loss before and after a step is one function."""
    return build_networks(with_dropout(CouchConfig.paper(), 0.0), seed=7)


def test_one_adam_step_lowers_the_contactnet_loss_on_a_fixed_batch(paper_without_dropout):
    net = paper_without_dropout.contactnet
    g = torch.Generator().manual_seed(8)
    condition, target, noise = (torch.randn(8, n, generator=g) for n in (2048, 6, 6))
    before, after = _adam_step_lowers(lambda: net.loss(condition, target, noise=noise).total, net, 1e-3)
    assert after < before


def test_one_adam_step_lowers_the_controlnet_loss_on_a_fixed_batch(paper_without_dropout):
    net = paper_without_dropout.controlnet
    g = torch.Generator().manual_seed(8)
    x, y = torch.randn(4, 8, 136, generator=g), torch.randn(4, 8, 70, generator=g)
    before, after = _adam_step_lowers(lambda: net.loss(net(x).prediction, y), net, 1e-3)
    assert after < before


def test_one_adam_step_lowers_the_posenet_loss_on_a_fixed_batch(paper_without_dropout):
    net = paper_without_dropout.posenet
    g = torch.Generator().manual_seed(8)
    x, gating, y = (torch.randn(8, n, generator=g) for n in (4684, 442, 536))
    before, after = _adam_step_lowers(lambda: net.loss(net(x, gating).prediction, y), net, 1e-4)
    assert after < before


def _overfit(loss_of, module: torch.nn.Module, steps: int, lr: float) -> tuple[float, float]:
    optimiser = torch.optim.Adam(module.parameters(), lr=lr)
    with torch.no_grad():
        start = loss_of().item()
    for _ in range(steps):
        optimiser.zero_grad()
        loss_of().backward()
        optimiser.step()
    with torch.no_grad():
        end = loss_of().item()
    return start, end


def test_contactnet_overfits_eight_samples():
    torch.manual_seed(9)
    net = ContactNet(ContactNetConfig(condition_hidden=(64, 16), posterior_hidden=(64,), decoder_hidden=(64,),
                                      latent_size=2), couch_layouts())
    condition, target = torch.randn(8, 2048), torch.randn(8, 6)
    noise = torch.zeros(8, 2)  # the posterior mean: the reconstruction term alone carries the fit
    start, end = _overfit(lambda: net.loss(condition, target, noise=noise).reconstruction, net, 150, 1e-3)
    assert end < 0.01 * start, (start, end)


def test_controlnet_overfits_eight_sequences():
    torch.manual_seed(10)
    net = ControlNet(ControlNetConfig(pose_hidden=(32,), control_hidden=(32,), lstm_hidden=64,
                                      trajectory_loss_weight=1.0, phase_loss_weight=1.0), couch_layouts())
    x, y = torch.randn(8, 12, 136), torch.randn(8, 12, 70)
    start, end = _overfit(lambda: net.loss(net(x).prediction, y), net, 200, 1e-2)
    assert end < 0.05 * start, (start, end)


def test_posenet_overfits_eight_samples():
    torch.manual_seed(11)
    net = PoseNet(PoseNetConfig(encoder_jt=(32,), encoder_g=(16,), encoder_e=(16,), encoder_i=(32,),
                                encoder_c=(16,), gating_hidden=(16,), expert_hidden=(64,), experts=4, dropout=0.0),
                  couch_layouts())
    x, gating, y = torch.randn(8, 4684), torch.randn(8, 442), torch.randn(8, 536)
    start, end = _overfit(lambda: net.loss(net(x, gating).prediction, y), net, 150, 1e-3)
    assert end < 0.01 * start, (start, end)


# ---- scheduled sampling --------------------------------------------------------------------------
def test_teacher_forcing_probability_follows_its_schedule():
    config = ControlNetConfig()  # the published code's epochs 3 to 10
    probabilities = [teacher_forcing_probability(e, config) for e in range(150)]
    assert probabilities[:4] == [1.0, 1.0, 1.0, 1.0]
    assert probabilities[5] == pytest.approx(1 - 2 / 7)
    assert probabilities[10:] == [0.0] * 140
    assert all(a >= b for a, b in pairwise(probabilities))
    sudden = replace(config, sampling_start_epoch=20, sampling_end_epoch=20)
    assert (teacher_forcing_probability(19, sudden), teacher_forcing_probability(20, sudden)) == (1.0, 0.0)
    with pytest.raises(UsageError, match="epoch"):
        teacher_forcing_probability(-1, config)


def _small_controlnet(seed: int) -> ControlNet:
    torch.manual_seed(seed)
    net = ControlNet(ControlNetConfig(pose_hidden=(16,), control_hidden=(16,), lstm_hidden=24), couch_layouts())
    g = torch.Generator().manual_seed(seed + 100)
    net.set_normalisation(torch.randn(136, generator=g), torch.rand(136, generator=g) + 0.5,
                          torch.randn(70, generator=g), torch.rand(70, generator=g) + 0.5)
    return net.eval()


def test_feedback_turns_predicted_trajectories_into_the_next_input_scaled_per_key():
    net = _small_controlnet(12)
    layouts = couch_layouts()
    raw = torch.randn(3, 70, generator=torch.Generator().manual_seed(13))
    fed = net.feedback(net.normalise_output(raw))
    scale = torch.tensor([1, 5 / 6, 4 / 6, 3 / 6, 2 / 6, 1 / 6, 0])  # (12 - j) / 6 for keys 6..12
    for hand in ("right", "left"):
        out_part = raw[:, layouts.controlnet_output.slice(f"hand_trajectories.{hand}")].reshape(3, 7, 3)
        in_slice = layouts.controlnet_input.slice(f"hand_trajectories.{hand}")
        expected = ((out_part * scale[:, None]).reshape(3, 21) - net.input_mean[in_slice]) / net.input_std[in_slice]
        got = fed[:, in_slice.start - 66:in_slice.stop - 66]
        assert torch.allclose(got, expected, atol=1e-5)


def test_rollout_with_full_teacher_forcing_equals_the_ground_truth_forward():
    net = _small_controlnet(14)
    x = torch.randn(3, 10, 136, generator=torch.Generator().manual_seed(15))
    result = scheduled_rollout(net, x, teacher_forcing=1.0, generator=torch.Generator().manual_seed(0))
    assert not result.own.any()
    assert torch.allclose(result.prediction, net(x).prediction, atol=1e-5)


def test_rollout_without_teacher_forcing_feeds_back_trajectories_and_keeps_true_phases():
    net = _small_controlnet(16)
    x = torch.randn(2, 8, 136, generator=torch.Generator().manual_seed(17))
    result = scheduled_rollout(net, x, teacher_forcing=0.0, generator=torch.Generator().manual_seed(0))
    assert not result.own[:, 0].any() and result.own[:, 1:].all()
    trajectories = couch_layouts().controlnet_input.slice("hand_trajectories")
    state, previous, expected = None, None, []
    with torch.no_grad():
        for t in range(x.shape[1]):
            frame = x[:, t].clone()
            if previous is not None:
                frame[:, trajectories] = net.feedback(previous)  # joint positions and local phases stay true
            out = net.step(frame, state)
            state, previous = out.state, out.prediction
            expected.append(previous)
    assert torch.allclose(result.prediction, torch.stack(expected, dim=1), atol=1e-5)
    assert not torch.allclose(result.prediction, net(x).prediction, atol=1e-3)


def test_rollout_uses_its_own_predictions_at_the_scheduled_rate_reproducibly():
    net = _small_controlnet(18)
    x = torch.randn(32, 60, 136, generator=torch.Generator().manual_seed(19))
    with torch.no_grad():
        a = scheduled_rollout(net, x, teacher_forcing=0.3, generator=torch.Generator().manual_seed(20))
        b = scheduled_rollout(net, x, teacher_forcing=0.3, generator=torch.Generator().manual_seed(20))
    share = a.own[:, 1:].float().mean().item()
    assert abs(share - 0.7) < 4 * math.sqrt(0.21 / (32 * 59))
    assert torch.equal(a.own, b.own) and torch.equal(a.prediction, b.prediction)
    with pytest.raises(UsageError, match="teacher_forcing"):
        scheduled_rollout(net, x, teacher_forcing=1.5)


# ---- seeds, configs, normalisation ----------------------------------------------------------------
def test_a_seed_fixes_the_initial_weights_and_leaves_the_global_generator_alone():
    config = CouchConfig.published_code()
    rng = torch.get_rng_state()
    a, b, c = (build_networks(config, seed=s) for s in (21, 21, 22))
    assert torch.equal(rng, torch.get_rng_state())
    for name in ("contactnet", "controlnet", "posenet"):
        sa, sb, sc = (getattr(n, name).state_dict() for n in (a, b, c))
        assert all(torch.equal(sa[k], sb[k]) for k in sa)
        assert not all(torch.equal(sa[k], sc[k]) for k in sa if sa[k].is_floating_point() and "mean" not in k
                       and "std" not in k)


@pytest.mark.parametrize("preset", [CouchConfig.paper, CouchConfig.published_code, CouchConfig.compact])
def test_configs_round_trip_through_json(preset):
    config = preset()
    again = CouchConfig.from_dict(json.loads(json.dumps(config.to_dict())))
    assert again == config
    for part in ("contactnet", "controlnet", "posenet"):
        sub = getattr(config, part)
        assert type(sub).from_dict(json.loads(json.dumps(sub.to_dict()))) == sub


def test_config_dicts_with_unknown_or_missing_keys_are_refused():
    data = CouchConfig.paper().to_dict()
    with pytest.raises(UsageError, match="unknown keys \\['latent'\\]"):
        CouchConfig.from_dict({**data, "contactnet": {**data["contactnet"], "latent": 6}}, "run.json")
    with pytest.raises(UsageError, match="run.json.posenet.*lacks \\['experts'\\]"):
        posenet = {k: v for k, v in data["posenet"].items() if k != "experts"}
        CouchConfig.from_dict({**data, "posenet": posenet}, "run.json")
    with pytest.raises(UsageError, match="unknown keys \\['extra'\\]"):
        CouchConfig.from_dict({**data, "extra": 1})
    with pytest.raises(UsageError, match="phases"):
        CouchConfig.from_dict({**data, "phases": "sine"})


@pytest.mark.parametrize("bad", [
    lambda: ContactNetConfig(latent_size=0),
    lambda: ContactNetConfig(condition_hidden=()),
    lambda: ContactNetConfig(condition_hidden=(512, 512.0)),
    lambda: ContactNetConfig(sample_std=0.0),
    lambda: ControlNetConfig(sampling_start_epoch=10, sampling_end_epoch=3),
    lambda: ControlNetConfig(lstm_hidden=True),
    lambda: PoseNetConfig(activation="swish"),
    lambda: PoseNetConfig(dropout=1.0),
    lambda: PoseNetConfig(experts=0),
])
def test_bad_config_values_are_refused(bad):
    with pytest.raises(UsageError):
        bad()


def test_normalisation_statistics_travel_in_the_state_dict():
    layouts = couch_layouts("ramp")
    config = replace(PoseNetConfig.published_code(), expert_hidden=(8,), experts=2)
    net = PoseNet(config, layouts)
    g = torch.Generator().manual_seed(23)
    stats = {"input": (torch.randn(4658, generator=g), torch.rand(4658, generator=g) + 0.1),
             "output": (torch.randn(536, generator=g), torch.rand(536, generator=g) + 0.1),
             "gating": (torch.randn(416, generator=g), torch.rand(416, generator=g) + 0.1)}
    net.set_normalisation(*stats["input"], *stats["output"], gating_mean=stats["gating"][0],
                          gating_std=stats["gating"][1])
    fresh = PoseNet(config, layouts)
    fresh.load_state_dict(net.state_dict())
    for name, (mean, std) in stats.items():
        assert torch.equal(getattr(fresh, f"{name}_mean"), mean) and torch.equal(getattr(fresh, f"{name}_std"), std)
    raw = torch.randn(2, 536, generator=g)
    assert torch.allclose(fresh.denormalise_output(fresh.normalise_output(raw)), raw, atol=1e-5)
    assert torch.allclose(fresh.normalise_input(stats["input"][0][None]), torch.zeros(1, 4658))


def test_bad_normalisation_statistics_are_refused():
    net = ContactNet(ContactNetConfig(condition_hidden=(8,), posterior_hidden=(), decoder_hidden=()), couch_layouts())
    ones, zeros = torch.ones(2048), torch.zeros(2048)
    with pytest.raises(UsageError, match="shape \\(6,\\)"):
        net.set_normalisation(zeros, ones, torch.zeros(5), torch.ones(5))
    with pytest.raises(UsageError, match="positive"):
        net.set_normalisation(zeros, zeros, torch.zeros(6), torch.ones(6))
    with pytest.raises(UsageError, match="non-finite"):
        net.set_normalisation(torch.full((2048,), float("nan")), ones, torch.zeros(6), torch.ones(6))
    assert torch.equal(net.input_std, ones)  # a refused call changes nothing


def test_feature_statistics_give_constant_features_a_unit_std_and_count_them():
    x = torch.randn(50, 4, 3, generator=torch.Generator().manual_seed(24))
    x[..., 1] = 2.5
    stats = feature_statistics(x)
    flat = x.reshape(-1, 3)
    assert stats.constant == 1
    assert torch.allclose(stats.mean, flat.mean(dim=0))
    assert stats.std[1] == 1.0
    assert torch.allclose(stats.std[[0, 2]], flat[:, [0, 2]].std(dim=0, unbiased=False), atol=1e-6)
    with pytest.raises(UsageError, match="non-finite"):
        feature_statistics(torch.tensor([[1.0, float("inf")]]))

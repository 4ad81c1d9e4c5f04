"""The three COUCH networks (supplementary section 2) as torch modules, with their configs.

Every size is a config value. ``paper()`` holds the supplementary's numbers; where the paper is
silent the choice is the published code's (shared/docs/couch.md) or, where that is unknown too,
ours, as each config's docstring says. ``published_code()`` holds the published code's values
where they differ from the paper (couch.md, "What the published COUCH code does"), with the
"ramp" local phases that give its feature sizes.

Input and output sizes are never config values: they come from the feature layouts
(synth.layout), picked by ``CouchConfig.phases``.

- ContactNet, a conditional VAE: the interaction sensor I (2,048) -> {512, 512, 64}; the target
  contacts (6) + that code -> (mu, logvar) of a latent of 6; z + the code -> the 6 contact values;
  loss reconstruction + 0.1 KL.
- ControlNet: the joint positions -> {128, 128}, the control signal (hand trajectories and local
  phases) -> {128, 128}, both into a 2-layer LSTM of hidden size 512, a linear head to the
  ControlNet output layout; scheduled sampling on the hand trajectories (``scheduled_rollout``).
- PoseNet, a mixture of 10 experts as in the Neural State Machine: five input encoders of three
  layers each (C {128,128,128}, {J,T} {512,512,512}, G {128,128,128}, I {512,512,512},
  E {256,256,256}) on ``CouchLayouts.encoder_slices()``; a gating network (3 layers, hidden 128)
  on the gating input to 10 softmax weights; a prediction network (3 layers, hidden 512) whose
  weights in every layer are the gated sum of the 10 experts' weights (NSM / MANN: parameters
  are blended, not outputs) to the 536 PoseNet outputs.

Parameter counts (``describe``; tests/test_networks.py recounts them by hand from the sizes):

| network | paper (starke phases) | published code (ramp phases) |
|---|---|---|
| ContactNet | 1,951,826 | 1,967,206 |
| ControlNet | 3,764,806 | 1,115,960 |
| PoseNet | 16,352,634 | 18,160,506 |
| all three | 22,069,266 | 21,243,672 |

Of PoseNet's at the paper's sizes: encoders 3,032,448, gating 74,506, experts 13,245,680. The
paper's 2-D phases widen C and the gating input by 26 and ControlNet's input and output by 14
each; the paper's sizes on the ramp layouts hold 22,053,636.

Features are normalised (z-scores) before they reach a network and its outputs come out
normalised: every module carries its statistics as buffers (``set_normalisation``), so a
checkpoint's state dict holds them, and offers ``normalise_input`` / ``denormalise_output``.
"""
from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from itertools import pairwise

import numpy as np
import torch
from torch import nn

from core.errors import UsageError
from synth.layout import CONTROL_TRAJECTORY_SCALE, ENCODER_INPUTS, FUTURE_KEYS, CouchLayouts, couch_layouts
from synth.phases import DEFAULT_PHASE_METHOD, PHASE_METHODS

log = logging.getLogger(__name__)

# torch's LeakyReLU slope (0.01) is used as is: couch.md names LeakyReLU for the published
# ControlNet but not a slope.
# torch's functional forms at the modules' defaults (ELU alpha 1, LeakyReLU slope 0.01): a call per
# layer without a module call, which at batch 1 costs as much as the small activation itself
ACTIVATIONS = {"elu": nn.functional.elu, "relu": nn.functional.relu, "leaky_relu": nn.functional.leaky_relu,
               "tanh": torch.tanh, "gelu": nn.functional.gelu}


# ---- configs -------------------------------------------------------------------------------------
def _check_sizes(owner: str, name: str, value, *, allow_empty: bool = False) -> None:
    if not isinstance(value, tuple) or (not value and not allow_empty) or not all(
            isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value):
        need = "a tuple of positive integers" + ("" if allow_empty else " (at least one)")
        raise UsageError(f"{owner}.{name} must be {need}, not {value!r}")


def _check_int(owner: str, name: str, value, *, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise UsageError(f"{owner}.{name} must be an integer >= {minimum}, not {value!r}")


def _check_float(owner: str, name: str, value, *, low: float, high: float | None = None,
                 low_open: bool = False, high_open: bool = True) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value > low if low_open else value >= low)
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if not ok:
        bounds = f"{'(' if low_open else '['}{low}, {high if high is not None else 'inf'}{')' if high_open else ']'}"
        raise UsageError(f"{owner}.{name} must be a number in {bounds}, not {value!r}")


def _check_activation(owner: str, value) -> None:
    if value not in ACTIVATIONS:
        raise UsageError(f"{owner}.activation must be one of {', '.join(ACTIVATIONS)}, not {value!r}")


def _config_dict(config) -> dict:
    """A flat config dataclass as JSON-ready values (tuples become lists)."""
    return {f.name: list(v) if isinstance(v := getattr(config, f.name), tuple) else v for f in fields(config)}


def _config_from(cls, data, where: str):
    """A flat config dataclass from ``to_dict``'s output: every field must be present, nothing else.
    Missing keys are refused rather than defaulted, so a stored config can never silently turn into
    the paper's sizes."""
    if not isinstance(data, Mapping):
        raise UsageError(f"{where}: a {cls.__name__} must be a JSON object, not {type(data).__name__}")
    names = [f.name for f in fields(cls)]
    unknown = sorted(set(data) - set(names))
    missing = [n for n in names if n not in data]
    if unknown or missing:
        raise UsageError(f"{where}: {cls.__name__} has unknown keys {unknown or 'none'} and lacks "
                         f"{missing or 'none'} (keys: {', '.join(names)})")
    values = {}
    for f in fields(cls):
        value = data[f.name]
        if isinstance(f.default, tuple):
            if not isinstance(value, (list, tuple)):
                raise UsageError(f"{where}: {cls.__name__}.{f.name} must be a list of sizes, not {value!r}")
            value = tuple(value)
        values[f.name] = value
    return cls(**values)


@dataclass(frozen=True)
class ContactNetConfig:
    """ContactNet, a conditional VAE over both hands' contact points given the interaction sensor I.

    The paper: the scene I is encoded through {512, 512, 64}, the latent z has 6 values, the KL
    weight is 0.1. Silent, and so ours: the posterior encoder (the target contacts + the scene
    code -> mu, log variance) and the decoder (z + the scene code -> contacts) have hidden layers
    {512, 512} like the scene encoder; ELU (the published PoseNet's; couch.md names none for the
    ContactNet); no dropout; z drawn from the prior N(0, 1) at inference (``sample_std`` 1).
    The published code: latent 16, KL weight 0.5, z ~ N(0, 2^2) when sampling.
    """

    condition_hidden: tuple[int, ...] = (512, 512, 64)
    posterior_hidden: tuple[int, ...] = (512, 512)
    decoder_hidden: tuple[int, ...] = (512, 512)
    latent_size: int = 6
    kl_weight: float = 0.1
    sample_std: float = 1.0
    activation: str = "elu"
    dropout: float = 0.0

    def __post_init__(self) -> None:
        owner = type(self).__name__
        _check_sizes(owner, "condition_hidden", self.condition_hidden)
        _check_sizes(owner, "posterior_hidden", self.posterior_hidden, allow_empty=True)
        _check_sizes(owner, "decoder_hidden", self.decoder_hidden, allow_empty=True)
        _check_int(owner, "latent_size", self.latent_size, minimum=1)
        _check_float(owner, "kl_weight", self.kl_weight, low=0.0)
        _check_float(owner, "sample_std", self.sample_std, low=0.0, low_open=True)
        _check_activation(owner, self.activation)
        _check_float(owner, "dropout", self.dropout, low=0.0, high=1.0)

    @classmethod
    def paper(cls) -> ContactNetConfig:
        return cls()

    @classmethod
    def published_code(cls) -> ContactNetConfig:
        return cls(latent_size=16, kl_weight=0.5, sample_std=2.0)

    def to_dict(self) -> dict:
        return _config_dict(self)

    @classmethod
    def from_dict(cls, data: Mapping, where: str = "config") -> ContactNetConfig:
        return _config_from(cls, data, where)


@dataclass(frozen=True)
class ControlNetConfig:
    """ControlNet: the pose and the control signal encoded, a recurrent core, a head.

    The paper: the pose and the control signal (hand trajectories and local phases) each through
    {128, 128}, a 2-layer LSTM of hidden size 512, scheduled sampling on the hand trajectories
    with ground-truth local phases, 60-frame training sequences. Silent, and so the published
    code's: LeakyReLU after every encoder layer; scheduled sampling from epoch 3 to epoch 10
    (the teacher-forcing probability falls linearly between them: our reading, couch.md gives
    the epochs only); loss weights 0.1 on the trajectories and 0.02 on the phase updates (the
    code's consistency (2) and first-key (5) terms belong to the training job). Silent and
    unknown, and so ours: a linear head (``head_hidden`` empty), no dropout. ``sequence_frames``
    is the training job's sequence length; ``scheduled_rollout`` carries the LSTM state through
    a whole sequence (the published code detaches it every frame, which couch.md marks a likely
    bug: not reproduced).
    The published code: an LSTM of hidden size 256.
    """

    pose_hidden: tuple[int, ...] = (128, 128)
    control_hidden: tuple[int, ...] = (128, 128)
    lstm_hidden: int = 512
    lstm_layers: int = 2
    head_hidden: tuple[int, ...] = ()
    activation: str = "leaky_relu"
    dropout: float = 0.0
    sequence_frames: int = 60
    sampling_start_epoch: int = 3
    sampling_end_epoch: int = 10
    trajectory_loss_weight: float = 0.1
    phase_loss_weight: float = 0.02

    def __post_init__(self) -> None:
        owner = type(self).__name__
        _check_sizes(owner, "pose_hidden", self.pose_hidden)
        _check_sizes(owner, "control_hidden", self.control_hidden)
        _check_int(owner, "lstm_hidden", self.lstm_hidden, minimum=1)
        _check_int(owner, "lstm_layers", self.lstm_layers, minimum=1)
        _check_sizes(owner, "head_hidden", self.head_hidden, allow_empty=True)
        _check_activation(owner, self.activation)
        _check_float(owner, "dropout", self.dropout, low=0.0, high=1.0)
        _check_int(owner, "sequence_frames", self.sequence_frames, minimum=2)
        _check_int(owner, "sampling_start_epoch", self.sampling_start_epoch, minimum=0)
        _check_int(owner, "sampling_end_epoch", self.sampling_end_epoch, minimum=self.sampling_start_epoch)
        _check_float(owner, "trajectory_loss_weight", self.trajectory_loss_weight, low=0.0)
        _check_float(owner, "phase_loss_weight", self.phase_loss_weight, low=0.0)

    @classmethod
    def paper(cls) -> ControlNetConfig:
        return cls()

    @classmethod
    def published_code(cls) -> ControlNetConfig:
        return cls(lstm_hidden=256)

    def to_dict(self) -> dict:
        return _config_dict(self)

    @classmethod
    def from_dict(cls, data: Mapping, where: str = "config") -> ControlNetConfig:
        return _config_from(cls, data, where)


@dataclass(frozen=True)
class PoseNetConfig:
    """PoseNet: input encoders, a gating network and a mixture of experts (Neural State Machine).

    The paper: encoders of three layers, C {128,128,128}, {J,T} {512,512,512}, G {128,128,128},
    I {512,512,512}, E {256,256,256}; gating and prediction networks of three layers with hidden
    sizes 128 and 512; 10 experts. Silent, and so the published code's (which follows NSM): ELU
    after every hidden layer and every encoder layer (the encoders' outputs are features, not
    predictions), dropout 0.3 before every layer (encoders, gating, experts). Experts are
    initialised each as torch initialises an ``nn.Linear`` (uniform in +-1 / sqrt(fan in)): ours.
    The published code: two-layer encoders {512,512} for J,T, E and I and {128,128} for G and C
    (its E encoder is 512 wide, not 256), gating hidden size 512.
    """

    encoder_jt: tuple[int, ...] = (512, 512, 512)
    encoder_g: tuple[int, ...] = (128, 128, 128)
    encoder_e: tuple[int, ...] = (256, 256, 256)
    encoder_i: tuple[int, ...] = (512, 512, 512)
    encoder_c: tuple[int, ...] = (128, 128, 128)
    gating_hidden: tuple[int, ...] = (128, 128)
    expert_hidden: tuple[int, ...] = (512, 512)
    experts: int = 10
    activation: str = "elu"
    dropout: float = 0.3

    def __post_init__(self) -> None:
        owner = type(self).__name__
        for name in ENCODER_INPUTS:
            _check_sizes(owner, f"encoder_{name.lower()}", self.encoder(name))
        _check_sizes(owner, "gating_hidden", self.gating_hidden, allow_empty=True)
        _check_sizes(owner, "expert_hidden", self.expert_hidden, allow_empty=True)
        _check_int(owner, "experts", self.experts, minimum=1)
        _check_activation(owner, self.activation)
        _check_float(owner, "dropout", self.dropout, low=0.0, high=1.0)

    def encoder(self, name: str) -> tuple[int, ...]:
        """The layer sizes of the encoder of ENCODER_INPUTS ``name`` ("JT", "G", "E", "I", "C")."""
        if name not in ENCODER_INPUTS:
            raise UsageError(f"PoseNet has no encoder {name!r} (it has {', '.join(ENCODER_INPUTS)})")
        return getattr(self, f"encoder_{name.lower()}")

    @classmethod
    def paper(cls) -> PoseNetConfig:
        return cls()

    @classmethod
    def published_code(cls) -> PoseNetConfig:
        return cls(encoder_jt=(512, 512), encoder_g=(128, 128), encoder_e=(512, 512), encoder_i=(512, 512),
                   encoder_c=(128, 128), gating_hidden=(512, 512))

    @classmethod
    def compact(cls) -> PoseNetConfig:
        """A PoseNet sized for a CPU (ours, not the paper's): the same structure with encoders of
        three layers C {64,64,64}, {J,T} {256,256,256}, G {64,64,64}, I {128,128,128},
        E {128,128,128}, gating {64,64} and 6 experts of {256,256}: 3.1 million parameters against
        16.4, 5.3x the paper's training pairs per second on one thread, and an expert table of 2.2
        million weights (8.8 MB, against 13.2 million and 53 MB) that stays in a CPU's cache at run time."""
        return cls(encoder_jt=(256, 256, 256), encoder_g=(64, 64, 64), encoder_e=(128, 128, 128),
                   encoder_i=(128, 128, 128), encoder_c=(64, 64, 64), gating_hidden=(64, 64),
                   expert_hidden=(256, 256), experts=6)

    def to_dict(self) -> dict:
        return _config_dict(self)

    @classmethod
    def from_dict(cls, data: Mapping, where: str = "config") -> PoseNetConfig:
        return _config_from(cls, data, where)


_PARTS = {"contactnet": ContactNetConfig, "controlnet": ControlNetConfig, "posenet": PoseNetConfig}


@dataclass(frozen=True)
class CouchConfig:
    """The three networks' configs and the local phase representation that picks their layouts
    ("starke": the paper's 2-D local motion phases; "ramp": the published code's scalar)."""

    contactnet: ContactNetConfig = field(default_factory=ContactNetConfig)
    controlnet: ControlNetConfig = field(default_factory=ControlNetConfig)
    posenet: PoseNetConfig = field(default_factory=PoseNetConfig)
    phases: str = DEFAULT_PHASE_METHOD

    def __post_init__(self) -> None:
        for name, cls in _PARTS.items():
            if not isinstance(getattr(self, name), cls):
                raise UsageError(f"CouchConfig.{name} must be a {cls.__name__}, not {type(getattr(self, name)).__name__}")
        if self.phases not in PHASE_METHODS:
            raise UsageError(f"CouchConfig.phases must be one of {', '.join(PHASE_METHODS)}, not {self.phases!r}")

    @classmethod
    def paper(cls) -> CouchConfig:
        return cls()

    @classmethod
    def published_code(cls) -> CouchConfig:
        return cls(ContactNetConfig.published_code(), ControlNetConfig.published_code(),
                   PoseNetConfig.published_code(), "ramp")

    @classmethod
    def compact(cls) -> CouchConfig:
        """Sizes for a CPU, on the paper's local phases: the paper's ContactNet, the ControlNet with the
        published code's LSTM of 256 (the paper: 512; a quarter of the weights a frame reads) and
        PoseNetConfig.compact() (ours)."""
        return cls(controlnet=ControlNetConfig(lstm_hidden=256), posenet=PoseNetConfig.compact())

    def layouts(self) -> CouchLayouts:
        return couch_layouts(self.phases)

    def to_dict(self) -> dict:
        return {"phases": self.phases, **{name: getattr(self, name).to_dict() for name in _PARTS}}

    @classmethod
    def from_dict(cls, data: Mapping, where: str = "config") -> CouchConfig:
        if not isinstance(data, Mapping):
            raise UsageError(f"{where}: a CouchConfig must be a JSON object, not {type(data).__name__}")
        names = ("phases", *_PARTS)
        unknown = sorted(set(data) - set(names))
        missing = [n for n in names if n not in data]
        if unknown or missing:
            raise UsageError(f"{where}: CouchConfig has unknown keys {unknown or 'none'} and lacks "
                             f"{missing or 'none'} (keys: {', '.join(names)})")
        parts = {name: c.from_dict(data[name], f"{where}.{name}") for name, c in _PARTS.items()}
        return cls(phases=data["phases"], **parts)


# ---- building blocks -----------------------------------------------------------------------------
@dataclass(frozen=True)
class LayerRow:
    """One row of a network's layer table: a linear map, an expert-blended linear map or an LSTM
    layer, its sizes, what follows it, and its parameter count."""

    name: str
    kind: str  # "linear", "experts" (blended linear) or "lstm"
    in_size: int
    out_size: int
    activation: str | None
    dropout: float  # applied to the layer's input
    parameters: int
    experts: int | None = None


class _MLP(nn.Module):
    """Dropout before and ``activation`` after each linear layer; the last layer's activation only
    when ``last_activation`` (an encoder's output is a feature; a prediction's is not)."""

    def __init__(self, in_size: int, sizes: tuple[int, ...], activation: str, dropout: float, *,
                 last_activation: bool) -> None:
        super().__init__()
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in pairwise((in_size, *sizes)))
        self.activation_name = activation
        self.activate = ACTIVATIONS[activation]
        self.dropout = nn.Dropout(dropout)
        self.activated = tuple(i < len(sizes) - 1 or last_activation for i in range(len(sizes)))

    @property
    def out_size(self) -> int:
        return self.layers[-1].out_features

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer, activated in zip(self.layers, self.activated):
            # nn.Linear's own forward without a module call per layer, and Dropout (the identity in
            # eval) only when training: a run-time frame goes through 23 such layers
            x = nn.functional.linear(self.dropout(x) if self.training else x, layer.weight, layer.bias)
            if activated:
                x = self.activate(x)
        return x

    def rows(self, prefix: str) -> list[LayerRow]:
        return [LayerRow(f"{prefix}.{i}", "linear", layer.in_features, layer.out_features,
                         self.activation_name if activated else None, self.dropout.p,
                         sum(p.numel() for p in layer.parameters()))
                for i, (layer, activated) in enumerate(zip(self.layers, self.activated))]


def _weight_version(w: torch.Tensor) -> tuple:
    """What a packed copy of ``w`` is kept against: its in-place version (an optimiser step, a loaded
    state), storage, device and dtype. A weight made under torch.inference_mode has no version
    counter: it is keyed by its storage alone."""
    return (None if w.is_inference() else w._version, w.data_ptr(), w.device, w.dtype)


class ExpertLinear(nn.Module):
    """A linear layer whose weights, per sample, are a weighted sum of K experts' weights.

    For sample b with expert weights alpha (B x K): W_b = sum_k alpha_bk W_k (in x out) and
    y_b = x_b W_b + sum_k alpha_bk c_k. Each expert is initialised as an ``nn.Linear`` of the same
    sizes would be (uniform in +-1 / sqrt(in)).

    Computed as y_b = sum_k alpha_bk (x_b W_k + c_k), the same sum in another order: every expert
    runs as one batched matmul and only (K x B x out) outputs are blended. Building each sample's
    W_b instead writes B x in x out weights per layer and was 8.6x slower to train at batch 32 on
    2 CPU cores. Without gradients (inference) the experts are read from one (in x K*out) copy
    made once per weight version: a single matrix product streams them, which at batch 1 on one
    thread is the blend's whole cost (memory-bound: every expert weight is read once per frame).
    """

    def __init__(self, in_size: int, out_size: int, experts: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_size)
        self.weight = nn.Parameter(torch.empty(experts, in_size, out_size).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(experts, out_size).uniform_(-bound, bound))

    @property
    def in_size(self) -> int:
        return self.weight.shape[1]

    @property
    def out_size(self) -> int:
        return self.weight.shape[2]

    def forward(self, x: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
        """x (B x in), alpha (B x K) -> (B x out)."""
        if torch.is_grad_enabled() and self.weight.requires_grad:
            per_expert = torch.matmul(x.unsqueeze(0), self.weight)  # (K x B x out): x_b W_k
            return torch.einsum("bk,kbo->bo", alpha, per_expert) + alpha @ self.bias
        experts, _, out = self.weight.shape
        per_expert = (x @ self._packed_weight()).view(x.shape[0], experts, out)  # (B x K x out)
        return torch.einsum("bk,bko->bo", alpha, per_expert) + alpha @ self.bias

    def _packed_weight(self) -> torch.Tensor:
        """(in x K*out): column k*out + o is expert k's output o; rebuilt when the weight changes
        (``_weight_version``: an optimiser step, a loaded state, a move to another device or dtype)."""
        w = self.weight
        key = _weight_version(w)
        cached = getattr(self, "_packed", None)
        if cached is None or cached[0] != key:
            with torch.no_grad():
                packed = w.detach().permute(1, 0, 2).reshape(w.shape[1], -1).contiguous()
            self._packed = cached = (key, packed)
        return cached[1]


class _ExpertMLP(nn.Module):
    """The prediction network: expert-blended layers, dropout before and ``activation`` after each
    but the last."""

    def __init__(self, in_size: int, sizes: tuple[int, ...], experts: int, activation: str, dropout: float) -> None:
        super().__init__()
        self.layers = nn.ModuleList(ExpertLinear(a, b, experts) for a, b in pairwise((in_size, *sizes)))
        self.activation_name = activation
        self.activate = ACTIVATIONS[activation]
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(self.dropout(x) if self.training else x, alpha)
            if i < len(self.layers) - 1:
                x = self.activate(x)
        return x

    def rows(self, prefix: str) -> list[LayerRow]:
        last = len(self.layers) - 1
        return [LayerRow(f"{prefix}.{i}", "experts", layer.in_size, layer.out_size,
                         self.activation_name if i < last else None, self.dropout.p,
                         sum(p.numel() for p in layer.parameters()), layer.weight.shape[0])
                for i, layer in enumerate(self.layers)]


def _lstm_rows(lstm: nn.LSTM, prefix: str) -> list[LayerRow]:
    rows = []
    for layer in range(lstm.num_layers):
        params = sum(p.numel() for name, p in lstm.named_parameters() if name.endswith(f"_l{layer}"))
        rows.append(LayerRow(f"{prefix}.{layer}", "lstm", lstm.input_size if layer == 0 else lstm.hidden_size,
                             lstm.hidden_size, None, lstm.dropout if layer > 0 else 0.0, params))
    return rows


def _check_features(x, size: int, what: str) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise UsageError(f"{what} must be a torch tensor, not {type(x).__name__}")
    if x.ndim < 2 or x.shape[-1] != size:
        raise UsageError(f"{what} needs (batch, ..., {size}) features, not {tuple(x.shape)}")
    return x


@dataclass(frozen=True)
class FeatureStatistics:
    """Per-feature mean and standard deviation of a training set; ``constant`` counts the features
    whose deviation was below the floor and was set to 1 (as the published code does), so that
    normalising leaves them at 0 instead of dividing by zero."""

    mean: torch.Tensor
    std: torch.Tensor
    constant: int


def feature_statistics(x: torch.Tensor, *, min_std: float = 1e-8) -> FeatureStatistics:
    """(N, F) or (N, T, F) features -> their per-feature statistics over every leading axis."""
    if not isinstance(x, torch.Tensor) or x.ndim < 2 or x.shape[0] < 1:
        raise UsageError(f"feature statistics need a (samples, ..., features) tensor, not {getattr(x, 'shape', x)!r}")
    flat = x.reshape(-1, x.shape[-1]).double()
    if not torch.isfinite(flat).all():
        bad = (~torch.isfinite(flat)).any(dim=0).nonzero().flatten().tolist()
        raise UsageError(f"feature statistics: non-finite values in features {bad[:10]}")
    mean = flat.mean(dim=0)
    std = flat.std(dim=0, unbiased=False)
    constant = std < min_std
    if constant.any():
        log.info("feature statistics: %d of %d features are constant; their std is set to 1",
                 int(constant.sum()), x.shape[-1])
    std = torch.where(constant, torch.ones_like(std), std)
    return FeatureStatistics(mean.float(), std.float(), int(constant.sum()))


class _Normalised(nn.Module):
    """Normalisation statistics as buffers, so that a checkpoint carries them; the identity (mean 0,
    std 1) until ``set_normalisation`` is called."""

    _STATS: tuple[str, ...] = ("input", "output")

    def _register_stats(self, sizes: Mapping[str, int]) -> None:
        for name, size in sizes.items():
            self.register_buffer(f"{name}_mean", torch.zeros(size))
            self.register_buffer(f"{name}_std", torch.ones(size))

    def _set_stats(self, name: str, mean, std) -> None:
        target_mean, target_std = getattr(self, f"{name}_mean"), getattr(self, f"{name}_std")
        size = target_mean.shape[0]
        values = []
        for what, v in (("mean", mean), ("std", std)):
            t = torch.as_tensor(np.asarray(v) if not isinstance(v, torch.Tensor) else v, dtype=torch.float32)
            if t.shape != (size,):
                raise UsageError(f"{type(self).__name__} {name} {what} must have shape ({size},), not {tuple(t.shape)}")
            if not torch.isfinite(t).all():
                raise UsageError(f"{type(self).__name__} {name} {what} has non-finite values")
            values.append(t)
        if (values[1] <= 0).any():
            bad = (values[1] <= 0).nonzero().flatten().tolist()
            raise UsageError(f"{type(self).__name__} {name} std must be positive; it is not at {bad[:10]} "
                             "(feature_statistics sets constant features' std to 1)")
        target_mean.copy_(values[0])
        target_std.copy_(values[1])

    def normalise_input(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.input_mean) / self.input_std

    def normalise_output(self, y: torch.Tensor) -> torch.Tensor:
        return (y - self.output_mean) / self.output_std

    def denormalise_output(self, y: torch.Tensor) -> torch.Tensor:
        return y * self.output_std + self.output_mean


# ---- ContactNet ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class ContactNetOutput:
    """reconstruction (B x 6, normalised), the posterior's mu and log variance and the drawn z (B x latent)."""

    reconstruction: torch.Tensor
    mu: torch.Tensor
    logvar: torch.Tensor
    z: torch.Tensor


@dataclass(frozen=True)
class VaeLoss:
    """total = reconstruction + kl_weight * kl; each a scalar tensor, averaged over the batch."""

    total: torch.Tensor
    reconstruction: torch.Tensor
    kl: torch.Tensor


class ContactNet(_Normalised):
    """The conditional VAE proposing one contact point per hand (chair frame) from the sensor I.

    condition: (B x 2,048) normalised ContactNet input; target: (B x 6) normalised ContactNet output.
    """

    def __init__(self, config: ContactNetConfig, layouts: CouchLayouts) -> None:
        super().__init__()
        self.config, self.layouts = config, layouts
        self.in_size = layouts.contactnet_input.total
        self.out_size = layouts.contactnet_output.total
        c = config
        self.condition_encoder = _MLP(self.in_size, c.condition_hidden, c.activation, c.dropout, last_activation=True)
        code = self.condition_encoder.out_size
        self.posterior = _MLP(self.out_size + code, (*c.posterior_hidden, 2 * c.latent_size), c.activation, c.dropout,
                              last_activation=False)
        self.decoder = _MLP(c.latent_size + code, (*c.decoder_hidden, self.out_size), c.activation, c.dropout,
                            last_activation=False)
        self._register_stats({"input": self.in_size, "output": self.out_size})

    def set_normalisation(self, input_mean, input_std, output_mean, output_std) -> None:
        """Statistics of the ContactNet input (2,048) and output (6) features."""
        self._set_stats("input", input_mean, input_std)
        self._set_stats("output", output_mean, output_std)

    def encode_condition(self, condition: torch.Tensor) -> torch.Tensor:
        return self.condition_encoder(_check_features(condition, self.in_size, "ContactNet condition"))

    def forward(self, condition: torch.Tensor, target: torch.Tensor, *, noise: torch.Tensor | None = None
                ) -> ContactNetOutput:
        """The posterior of z given target and condition, z = mu + exp(logvar / 2) * noise (noise
        N(0, 1) drawn when not given) and its decoding."""
        code = self.encode_condition(condition)
        target = _check_features(target, self.out_size, "ContactNet target")
        mu, logvar = self.posterior(torch.cat([target, code], dim=-1)).chunk(2, dim=-1)
        if noise is None:
            noise = torch.randn_like(mu)
        elif noise.shape != mu.shape:
            raise UsageError(f"ContactNet noise must have shape {tuple(mu.shape)}, not {tuple(noise.shape)}")
        z = mu + torch.exp(0.5 * logvar) * noise
        return ContactNetOutput(self.decoder(torch.cat([z, code], dim=-1)), mu, logvar, z)

    def loss(self, condition: torch.Tensor, target: torch.Tensor, *, noise: torch.Tensor | None = None) -> VaeLoss:
        """Squared error summed over the 6 values and KL(q(z | target, I) || N(0, 1)) summed over z,
        both averaged over the batch (the paper gives the weight, not the reductions)."""
        out = self(condition, target, noise=noise)
        reconstruction = (out.reconstruction - target).pow(2).sum(dim=-1).mean()
        kl = (-0.5 * (1 + out.logvar - out.mu.pow(2) - out.logvar.exp()).sum(dim=-1)).mean()
        return VaeLoss(reconstruction + self.config.kl_weight * kl, reconstruction, kl)

    def sample(self, condition: torch.Tensor, z: torch.Tensor | None = None, *,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """(B x 2,048) -> (B x 6) normalised contacts decoded from z (drawn from N(0, sample_std^2)
        when not given)."""
        code = self.encode_condition(condition)
        shape = (code.shape[0], self.config.latent_size)
        if z is None:
            z = torch.randn(shape, generator=generator, device=code.device, dtype=code.dtype) * self.config.sample_std
        elif tuple(z.shape) != shape:
            raise UsageError(f"ContactNet z must have shape {shape}, not {tuple(z.shape)}")
        return self.decoder(torch.cat([z, code], dim=-1))

    def layer_rows(self) -> list[LayerRow]:
        return (self.condition_encoder.rows("condition_encoder") + self.posterior.rows("posterior")
                + self.decoder.rows("decoder"))


# ---- ControlNet ----------------------------------------------------------------------------------
def _lstm_cell_step(lstm: nn.LSTM, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor] | None
                    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
    """One frame of a unidirectional ``nn.LSTM`` with biases and no projection, in eval mode: x (B x
    in), state (h, c) each (layers x B x hidden) or None (zeros) -> (top h (B x hidden), (h, c)).
    The same cell as torch's (gates i, f, g, o from W_ih x + b_ih + W_hh h + b_hh), each layer one
    matrix product of [x, h] with the two weights packed side by side (made once per weight
    version, as ExpertLinear packs its experts). At batch 1 on one CPU thread torch's own LSTM call
    costs 0.62 ms for the compact ControlNet's 2 x 256 layers, this 0.22 ms: the LSTM was the
    largest single cost of a run-time frame."""
    hidden, layers = lstm.hidden_size, lstm.num_layers
    if x.ndim != 2 or x.shape[1] != lstm.input_size:
        raise UsageError(f"the LSTM step needs (batch, {lstm.input_size}) input, not {tuple(x.shape)}")
    if state is None:
        zeros = x.new_zeros(layers, x.shape[0], hidden)
        state = (zeros, zeros)
    h0, c0 = state
    wanted = (layers, x.shape[0], hidden)
    for name, t in (("h", h0), ("c", c0)):  # nn.LSTM refuses these too; a broadcast would be silently wrong
        if tuple(t.shape) != wanted or t.dtype != x.dtype or t.device != x.device:
            raise UsageError(f"the LSTM state's {name} must be {wanted} {x.dtype} on {x.device}, not "
                             f"{tuple(t.shape)} {t.dtype} on {t.device}")
    packed = _packed_lstm(lstm)
    top, hs, cs = x, [], []
    for layer in range(layers):
        weight, bias = packed[layer]
        gates = torch.addmm(bias, torch.cat([top, h0[layer]], dim=1), weight)
        s = torch.sigmoid(gates)
        c = s[:, hidden:2 * hidden] * c0[layer] + s[:, :hidden] * torch.tanh(gates[:, 2 * hidden:3 * hidden])
        top = s[:, 3 * hidden:] * torch.tanh(c)
        hs.append(top)
        cs.append(c)
    return top, (torch.stack(hs), torch.stack(cs))


def _packed_lstm(lstm: nn.LSTM) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per layer ((in + hidden) x 4 hidden weight, (4 hidden,) bias), rebuilt when a weight changes."""
    if lstm.bidirectional or lstm.proj_size or not lstm.bias:
        raise UsageError("the packed LSTM step needs a unidirectional LSTM with biases and no projection")
    weights = [getattr(lstm, f"{kind}_l{layer}") for layer in range(lstm.num_layers)
               for kind in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")]
    key = tuple(_weight_version(w) for w in weights)
    cached = getattr(lstm, "_couch_packed", None)
    if cached is None or cached[0] != key:
        with torch.no_grad():
            packed = [(torch.cat([w_ih, w_hh], dim=1).t().contiguous(), (b_ih + b_hh).contiguous())
                      for w_ih, w_hh, b_ih, b_hh in (weights[i:i + 4] for i in range(0, len(weights), 4))]
        cached = (key, packed)
        lstm._couch_packed = cached
    return cached[1]


@dataclass(frozen=True)
class ControlNetOutput:
    """prediction (B x T x out or B x out, normalised ControlNet output) and the LSTM state (h, c),
    each (layers x B x hidden)."""

    prediction: torch.Tensor
    state: tuple[torch.Tensor, torch.Tensor]


class ControlNet(_Normalised):
    """Pose MLP and control MLP into an LSTM and a head, frame by frame over a sequence.

    Input: the normalised ControlNet input (joint positions, hand trajectories, local phases);
    the pose MLP reads the joint positions, the control MLP the rest.
    """

    def __init__(self, config: ControlNetConfig, layouts: CouchLayouts) -> None:
        super().__init__()
        self.config, self.layouts = config, layouts
        inputs, outputs = layouts.controlnet_input, layouts.controlnet_output
        self.in_size, self.out_size = inputs.total, outputs.total
        self.pose_slice = inputs.slice("joint_positions")
        trajectories, phases = inputs.slice("hand_trajectories"), inputs.slice("local_phases")
        if not (self.pose_slice.stop == trajectories.start and trajectories.stop == phases.start
                and phases.stop == inputs.total):
            raise UsageError("ControlNet input must be the joint positions, then the hand trajectories and local phases")
        self.control_slice = slice(trajectories.start, phases.stop)
        self.trajectory_slice = trajectories
        self.output_trajectory_slice = outputs.slice("hand_trajectories")
        self.output_phase_slice = outputs.slice("phase_updates")
        self.register_buffer("trajectory_scale", _trajectory_scale(layouts), persistent=False)

        c = config
        self.pose_encoder = _MLP(self.pose_slice.stop - self.pose_slice.start, c.pose_hidden, c.activation, c.dropout,
                                 last_activation=True)
        self.control_encoder = _MLP(self.control_slice.stop - self.control_slice.start, c.control_hidden,
                                    c.activation, c.dropout, last_activation=True)
        self.lstm = nn.LSTM(self.pose_encoder.out_size + self.control_encoder.out_size, c.lstm_hidden, c.lstm_layers,
                            batch_first=True, dropout=c.dropout if c.lstm_layers > 1 else 0.0)
        self.head = _MLP(c.lstm_hidden, (*c.head_hidden, self.out_size), c.activation, c.dropout,
                         last_activation=False)
        self._register_stats({"input": self.in_size, "output": self.out_size})

    def set_normalisation(self, input_mean, input_std, output_mean, output_std) -> None:
        """Statistics of the ControlNet input and output features."""
        self._set_stats("input", input_mean, input_std)
        self._set_stats("output", output_mean, output_std)

    def forward(self, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor] | None = None) -> ControlNetOutput:
        """x (B x T x in) normalised, state (h, c) or None (zeros) -> predictions (B x T x out)."""
        x = _check_features(x, self.in_size, "ControlNet input")
        if x.ndim != 3:
            raise UsageError(f"ControlNet input must be (batch, frames, {self.in_size}), not {tuple(x.shape)}")
        hidden, state = self.lstm(self._encode(x), state)
        return ControlNetOutput(self.head(hidden), state)

    def _encode(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.pose_encoder(x[..., self.pose_slice]),
                          self.control_encoder(x[..., self.control_slice])], dim=-1)

    def step(self, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor] | None = None) -> ControlNetOutput:
        """One frame: x (B x in) -> prediction (B x out) and the next state. Without gradients in
        eval mode (the run time) the LSTM runs as ``_lstm_cell_step``."""
        x = _check_features(x, self.in_size, "ControlNet input")
        if x.ndim != 2:
            raise UsageError(f"ControlNet.step needs one frame (batch, {self.in_size}), not {tuple(x.shape)}")
        if self.training or torch.is_grad_enabled():
            out = self(x[:, None], state)
            return ControlNetOutput(out.prediction[:, 0], out.state)
        hidden, state = _lstm_cell_step(self.lstm, self._encode(x), state)
        return ControlNetOutput(self.head(hidden), state)

    def feedback(self, prediction: torch.Tensor) -> torch.Tensor:
        """(..., out) normalised prediction of frame t -> (..., 42) normalised hand trajectories of
        the input of frame t + 1: the predicted (hand point - target) at t + 1/30 s, scaled per key
        by CONTROL_TRAJECTORY_SCALE as the input is."""
        raw = self.denormalise_output(prediction)[..., self.output_trajectory_slice] * self.trajectory_scale
        return (raw - self.input_mean[self.trajectory_slice]) / self.input_std[self.trajectory_slice]

    def loss(self, prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Weighted mean squared errors of the hand trajectories and the phase updates (normalised)."""
        if prediction.shape != target.shape:
            raise UsageError(f"ControlNet loss: prediction {tuple(prediction.shape)} and target "
                             f"{tuple(target.shape)} differ")
        error = (prediction - target).pow(2)
        return (self.config.trajectory_loss_weight * error[..., self.output_trajectory_slice].mean()
                + self.config.phase_loss_weight * error[..., self.output_phase_slice].mean())

    def layer_rows(self) -> list[LayerRow]:
        return (self.pose_encoder.rows("pose_encoder") + self.control_encoder.rows("control_encoder")
                + _lstm_rows(self.lstm, "lstm") + self.head.rows("head"))


def _trajectory_scale(layouts: CouchLayouts) -> torch.Tensor:
    """(42,) the input's per-value trajectory scale, per hand block and key (CONTROL_TRAJECTORY_SCALE)."""
    inputs, outputs = layouts.controlnet_input, layouts.controlnet_output
    scales = []
    for block, out_block in zip(inputs.block("hand_trajectories").parts.blocks,
                                outputs.block("hand_trajectories").parts.blocks):
        if block.count != len(FUTURE_KEYS) or (block.name, block.size) != (out_block.name, out_block.size):
            raise UsageError(f"ControlNet hand trajectories {block.name}: input and output are laid out differently")
        scales.append(np.repeat(CONTROL_TRAJECTORY_SCALE, block.width))
    return torch.as_tensor(np.concatenate(scales), dtype=torch.float32)


def teacher_forcing_probability(epoch: int, config: ControlNetConfig) -> float:
    """The probability that a frame's input hand trajectories are the ground truth in ``epoch``
    (0-based): 1 before ``sampling_start_epoch``, falling linearly to 0 at ``sampling_end_epoch``,
    0 from there on."""
    if isinstance(epoch, bool) or not isinstance(epoch, int) or epoch < 0:
        raise UsageError(f"epoch must be an integer >= 0, not {epoch!r}")
    start, end = config.sampling_start_epoch, config.sampling_end_epoch
    if epoch < start:
        return 1.0
    if epoch >= end:
        return 0.0
    return 1.0 - (epoch - start) / (end - start)


@dataclass(frozen=True)
class RolloutResult:
    """predictions (B x T x out, normalised), own (B x T bool: the frame's input trajectories were
    the model's own prediction of the frame before) and the final LSTM state."""

    prediction: torch.Tensor
    own: torch.Tensor
    state: tuple[torch.Tensor, torch.Tensor]


def scheduled_rollout(model: ControlNet, inputs: torch.Tensor, *, teacher_forcing: float,
                      generator: torch.Generator | None = None,
                      state: tuple[torch.Tensor, torch.Tensor] | None = None,
                      detach_feedback: bool = True) -> RolloutResult:
    """Scheduled sampling over ground-truth input sequences (B x T x in, normalised).

    Frame by frame, the LSTM state carried through the whole sequence: for every sequence and
    every frame after the first, with probability 1 - ``teacher_forcing`` the input's hand
    trajectories are replaced by ``model.feedback`` of the model's prediction of the frame
    before; joint positions and local phases always stay ground truth (the paper). A fed-back
    prediction is detached (``detach_feedback``): it is an input, as a sampled token is in
    scheduled sampling, and the loss does not reach back through it.
    """
    inputs = _check_features(inputs, model.in_size, "ControlNet rollout input")
    if inputs.ndim != 3:
        raise UsageError(f"ControlNet rollout input must be (batch, frames, {model.in_size}), not {tuple(inputs.shape)}")
    _check_float("scheduled_rollout", "teacher_forcing", teacher_forcing, low=0.0, high=1.0, high_open=False)
    batch, frames = inputs.shape[:2]
    draws = torch.rand((batch, frames), generator=generator, device=inputs.device)
    own = draws >= teacher_forcing
    own[:, 0] = False
    trajectories = model.trajectory_slice
    predictions, previous = [], None
    for t in range(frames):
        x = inputs[:, t]
        if previous is not None and bool(own[:, t].any()):
            fed = model.feedback(previous.detach() if detach_feedback else previous)
            x = torch.cat([x[:, :trajectories.start],
                           torch.where(own[:, t, None], fed, x[:, trajectories]),
                           x[:, trajectories.stop:]], dim=-1)
        out = model.step(x, state)
        state, previous = out.state, out.prediction
        predictions.append(previous)
    return RolloutResult(torch.stack(predictions, dim=1), own, state)


# ---- PoseNet -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PoseNetOutput:
    """prediction (B x 536, normalised PoseNet output) and the gating network's expert weights (B x K)."""

    prediction: torch.Tensor
    expert_weights: torch.Tensor


class PoseNet(_Normalised):
    """Input encoders, gating network and expert-blended prediction network.

    x: (B x posenet_input) normalised; gating: (B x gating_input) normalised.
    """

    def __init__(self, config: PoseNetConfig, layouts: CouchLayouts) -> None:
        super().__init__()
        self.config, self.layouts = config, layouts
        self.in_size = layouts.posenet_input.total
        self.gating_size = layouts.gating_input.total
        self.out_size = layouts.posenet_output.total
        self.encoder_slices = layouts.encoder_slices()
        c = config
        self.encoders = nn.ModuleDict({
            name: _MLP(s.stop - s.start, c.encoder(name), c.activation, c.dropout, last_activation=True)
            for name, s in self.encoder_slices.items()})
        self.gating = _MLP(self.gating_size, (*c.gating_hidden, c.experts), c.activation, c.dropout,
                           last_activation=False)
        features = sum(e.out_size for e in self.encoders.values())
        self.experts = _ExpertMLP(features, (*c.expert_hidden, self.out_size), c.experts, c.activation, c.dropout)
        self._register_stats({"input": self.in_size, "gating": self.gating_size, "output": self.out_size})

    def set_normalisation(self, input_mean, input_std, output_mean, output_std, *, gating_mean, gating_std) -> None:
        """Statistics of the PoseNet input, output and gating input features."""
        self._set_stats("input", input_mean, input_std)
        self._set_stats("output", output_mean, output_std)
        self._set_stats("gating", gating_mean, gating_std)

    def normalise_gating(self, g: torch.Tensor) -> torch.Tensor:
        return (g - self.gating_mean) / self.gating_std

    def expert_weights(self, gating: torch.Tensor) -> torch.Tensor:
        """(B x gating_input) -> (B x K) softmax weights."""
        return torch.softmax(self.gating(_check_features(gating, self.gating_size, "PoseNet gating input")), dim=-1)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """(B x posenet_input) -> (B x features): the encoders' outputs side by side, in ENCODER_INPUTS order."""
        x = _check_features(x, self.in_size, "PoseNet input")
        return torch.cat([self.encoders[name](x[..., s]) for name, s in self.encoder_slices.items()], dim=-1)

    def forward(self, x: torch.Tensor, gating: torch.Tensor) -> PoseNetOutput:
        if x.ndim != 2 or gating.ndim != 2 or x.shape[0] != gating.shape[0]:
            raise UsageError(f"PoseNet needs (batch, {self.in_size}) inputs and (batch, {self.gating_size}) gating "
                             f"inputs of one batch, not {tuple(x.shape)} and {tuple(gating.shape)}")
        alpha = self.expert_weights(gating)
        return PoseNetOutput(self.experts(self.encode(x), alpha), alpha)

    def loss(self, prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Mean squared error over the normalised outputs (the published code's loss)."""
        if prediction.shape != target.shape:
            raise UsageError(f"PoseNet loss: prediction {tuple(prediction.shape)} and target "
                             f"{tuple(target.shape)} differ")
        return (prediction - target).pow(2).mean()

    def layer_rows(self) -> list[LayerRow]:
        rows = []
        for name, encoder in self.encoders.items():
            rows += encoder.rows(f"encoders.{name}")
        return rows + self.gating.rows("gating") + self.experts.rows("experts")


# ---- the three together, and their description ---------------------------------------------------
@dataclass(frozen=True)
class CouchNetworks:
    contactnet: ContactNet
    controlnet: ControlNet
    posenet: PoseNet


def build_networks(config: CouchConfig, *, seed: int | None = None) -> CouchNetworks:
    """The three networks of a config, on its layouts; with ``seed``, their initial weights come from
    that seed (torch's global generator is left as it was)."""
    if not isinstance(config, CouchConfig):
        raise UsageError(f"build_networks needs a CouchConfig, not {type(config).__name__}")
    layouts = config.layouts()

    def build() -> CouchNetworks:
        return CouchNetworks(ContactNet(config.contactnet, layouts), ControlNet(config.controlnet, layouts),
                             PoseNet(config.posenet, layouts))

    if seed is None:
        return build()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build()


NETWORKS = (ContactNet, ControlNet, PoseNet)


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def layer_table(module: nn.Module) -> list[dict]:
    """Per layer: name, kind, in and out sizes, activation, input dropout, parameters (experts for
    a blended layer), JSON-ready. Their parameters add up to the module's."""
    if not isinstance(module, NETWORKS):
        raise UsageError(f"layer_table describes a ContactNet, ControlNet or PoseNet, not {type(module).__name__}")
    rows = [asdict(r) for r in module.layer_rows()]
    counted, total = sum(r["parameters"] for r in rows), parameter_count(module)
    if counted != total:
        raise UsageError(f"{type(module).__name__}: its layer table counts {counted} parameters, the module {total}")
    return rows


def describe(module: nn.Module) -> dict:
    """A network's name, parameter count, config, feature layout and layer table, JSON-ready."""
    rows = layer_table(module)
    return {"network": type(module).__name__, "parameters": parameter_count(module),
            "layout_version": module.layouts.version, "layout_fingerprint": module.layouts.fingerprint(),
            "config": module.config.to_dict(), "layers": rows}


def with_dropout(config: CouchConfig, dropout: float) -> CouchConfig:
    """The same config with every network's dropout set to ``dropout`` (e.g. 0 for an exact check)."""
    return replace(config, contactnet=replace(config.contactnet, dropout=dropout),
                   controlnet=replace(config.controlnet, dropout=dropout),
                   posenet=replace(config.posenet, dropout=dropout))

"""Training the three COUCH networks on a built features folder (`cli.py dataset build`).

Why here: the epoch loop, the datasets and the checkpointing are the models' own maths and state;
the job (jobs/train.py) only parses options, draws the progress bar and the loss curve.

Data (what jobs/dataset.py writes): DIR/manifest.json, DIR/stats.npz and one npz per sequence. A
manifest of another layout version or fingerprint than synth.layout builds, or of other phases
than the config's, is refused, as are missing or misshapen arrays (InputError naming the file).
- PoseNet pairs: the PoseNet input of frame t (J T G E I C end to end) and the gating input of t
  -> the PoseNet output of t (t + 1/30 s), where ``pair_valid``.
- ControlNet windows: ``sequence_frames`` (60) consecutive valid pairs, the ``controlnet`` input of
  each frame -> its ``controlnet_output``; windows start every ``window_stride`` frames of a run of
  valid pairs (default 60: each pair once per epoch, as the per-frame networks see theirs). The
  LSTM state is carried through a window and starts at zero in each.
- ContactNet pairs: ``contactnet_input`` -> ``contactnet_output``; the reconstruction loss only on
  the hands whose ``contactnet_mask`` is set (a hand without a contact has no point to learn), and
  pairs with neither hand set left out (counted on the log).
Every network gets the train split's statistics (stats.npz) through ``set_normalisation`` before
training, so its checkpoint carries them; batches are normalised by the module's own buffers.

Optimisers (supplementary section 2): Adam; ContactNet lr 1e-3, constant; ControlNet lr 1e-3 and
PoseNet lr 1e-4, each cosine-decayed per epoch to 5e-6 (CosineAnnealingLR over the planned epochs);
150 epochs. The paper gives no batch size: 32 for every network (ours; the published PoseNet code
uses 32). ControlNet: scheduled sampling on the hand trajectories with the probability of
synth.networks.teacher_forcing_probability for the epoch, local phases always ground truth; its
validation loss feeds every frame's trajectories back (teacher forcing 0, as at run time).

Determinism: with a seed the initial weights, the shuffling (a torch.Generator), dropout and the
VAE noise (torch's global generator) and the scheduled-sampling draws (a generator of their own)
are fixed; on CPU torch.use_deterministic_algorithms is on while training. A checkpoint is written
atomically after every epoch with the optimiser, scheduler, RNG and generator states
(synth.checkpoint) and the settings (batch size, learning rates, stride: TrainingState.settings),
so a resumed run continues bit for bit.
"""
from __future__ import annotations

import contextlib
import copy
import json
import logging
import math
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch
from torch import nn

from core.errors import InputError, UsageError
from core.files import file_sha256, load_npz
from synth.checkpoint import (
    NETWORK_CLASSES,
    Checkpoint,
    DatasetProvenance,
    NetworkRun,
    TrainingState,
    load_checkpoint,
    network_run,
    save_checkpoint,
)
from synth.layout import DATASET_MANIFEST_FORMAT, CouchLayouts, layouts_for
from synth.networks import (
    ContactNet,
    ContactNetConfig,
    ControlNet,
    ControlNetConfig,
    CouchConfig,
    PoseNet,
    PoseNetConfig,
    scheduled_rollout,
    teacher_forcing_probability,
)

log = logging.getLogger(__name__)

NETWORK_NAMES = tuple(NETWORK_CLASSES)
SPLITS = ("train", "test")


# ---- settings --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TrainSettings:
    """How one network is trained. ``paper(network)`` holds supplementary section 2's values.

    ``lr`` the initial Adam learning rate; ``final_lr`` the cosine decay's end (None: constant, the
    ContactNet); ``batch_size`` samples per step (pairs, or windows for the ControlNet; the paper is
    silent: 32, ours); ``window_stride`` frames between ControlNet window starts (ours: 60, windows
    do not overlap)."""

    network: str
    epochs: int = 150
    batch_size: int = 32
    lr: float = 1e-3
    final_lr: float | None = None
    window_stride: int = 60

    def __post_init__(self) -> None:
        if self.network not in NETWORK_NAMES:
            raise UsageError(f"network must be one of {', '.join(NETWORK_NAMES)}, not {self.network!r}")
        for name in ("epochs", "batch_size", "window_stride"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise UsageError(f"TrainSettings.{name} must be an integer >= 1, not {value!r}")
        for name in ("lr", "final_lr"):
            value = getattr(self, name)
            if value is None and name == "final_lr":
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value)
                                                                                       and value > 0):
                raise UsageError(f"TrainSettings.{name} must be a positive number, not {value!r}")

    @classmethod
    def paper(cls, network: str) -> TrainSettings:
        if network not in PAPER_RATES:
            raise UsageError(f"network must be one of {', '.join(NETWORK_NAMES)}, not {network!r}")
        lr, final_lr = PAPER_RATES[network]
        return cls(network, lr=lr, final_lr=final_lr)

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, data, where: str = "settings") -> TrainSettings:
        names = {f.name for f in fields(cls)}
        if not isinstance(data, Mapping) or set(data) != names:
            raise InputError(f"{where}: training settings must have exactly the keys {sorted(names)}, not {data!r}")
        try:
            return cls(**data)
        except UsageError as error:
            raise InputError(f"{where}: {error}") from None


# network -> (initial lr, final lr of the cosine decay or None): supplementary section 2
PAPER_RATES = {"contactnet": (1e-3, None), "controlnet": (1e-3, 5e-6), "posenet": (1e-4, 5e-6)}


# ---- the features folder ----------------------------------------------------------------------------
@dataclass(frozen=True)
class FeatureFolder:
    """A checked features folder: its manifest, layouts, train-split statistics and provenance."""

    root: Path
    manifest: dict
    layouts: CouchLayouts
    stats: dict[str, np.ndarray]
    provenance: DatasetProvenance

    def files(self, split: str) -> list[Path]:
        if split not in SPLITS:
            raise UsageError(f"split must be one of {', '.join(SPLITS)}, not {split!r}")
        return [self.root / row["file"] for row in self.manifest["sequences"] if row["split"] == split]


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: no such file (is {path.parent} a folder built by `cli.py dataset build`?)") \
            from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise InputError(f"{path}: not readable JSON ({error})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: not a features manifest (a JSON object)")
    return data


def _read_arrays(path: Path, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The named arrays of an npz (only those: a ContactNet run need not read the PoseNet blocks)."""
    return load_npz(path, "npz without pickles", keys=names,
                    missing_hint=" (rebuild it with `cli.py dataset build`)")


def open_features(root: str | Path, config: CouchConfig) -> FeatureFolder:
    """Check DIR's manifest against this code's layouts and ``config``'s phases and read stats.npz."""
    root = Path(root)
    path = root / "manifest.json"
    manifest = _read_json(path)
    if manifest.get("format") != DATASET_MANIFEST_FORMAT:
        raise InputError(f"{path}: not a {DATASET_MANIFEST_FORMAT} manifest (format {manifest.get('format')!r})")
    for key in ("layout_version", "layout_fingerprint", "phases", "sequences", "split", "source", "stats"):
        if key not in manifest:
            raise InputError(f"{path}: lacks {key!r}")
    version, fingerprint = manifest["layout_version"], manifest["layout_fingerprint"]
    try:
        layouts = layouts_for(version, fingerprint)
    except UsageError as error:
        raise InputError(f"{path}: built with feature layout {version!r}, which this code does not build as it was "
                         f"({error}); rebuild the features with `cli.py dataset build`") from None
    if manifest["phases"] != layouts.phases:
        raise InputError(f"{path}: its phases {manifest['phases']!r} disagree with its layout {version}")
    if layouts.phases != config.phases:
        raise InputError(f"{path}: built with {layouts.phases!r} local phases, the networks' config uses "
                         f"{config.phases!r}: pass --phases {layouts.phases} or rebuild with --phases {config.phases}")
    rows = manifest["sequences"]
    if not isinstance(rows, list) or not all(isinstance(r, dict) and {"file", "split"} <= set(r) for r in rows):
        raise InputError(f"{path}: 'sequences' must be a list of objects with 'file' and 'split'")
    stats_path = root / str(manifest["stats"])
    stats = _read_arrays(stats_path, STATS_ARRAYS)
    widths = _widths(layouts)
    for name in STATS_ARRAYS:
        base = name.rsplit("_", 1)[0]
        shape = stats[name].shape
        if shape != (widths[base],) or not np.isfinite(stats[name]).all():
            raise InputError(f"{stats_path}: {name} must be {widths[base]} finite values, not shape {shape}")
        if name.endswith("_std") and not (stats[name] > 0).all():
            raise InputError(f"{stats_path}: {name} has values <= 0")
    train = [r for r in rows if r["split"] == "train"]
    frames = manifest.get("stats_train_frames")
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 0:
        raise InputError(f"{path}: 'stats_train_frames' must be a count, not {frames!r}")
    provenance = DatasetProvenance(str(manifest["source"]), version, file_sha256(stats_path), len(train),
                                   sum(r["split"] == "test" for r in rows), frames)
    return FeatureFolder(root, manifest, layouts, stats, provenance)


STATS_ARRAYS = tuple(f"{name}_{kind}" for name in ("posenet_input", "gating_input", "posenet_output",
                                                   "controlnet_input", "controlnet_output", "contactnet_input",
                                                   "contactnet_output") for kind in ("mean", "std"))


def _widths(layouts: CouchLayouts) -> dict[str, int]:
    return {"posenet_input": layouts.posenet_input.total, "gating_input": layouts.gating_input.total,
            "posenet_output": layouts.posenet_output.total, "controlnet_input": layouts.controlnet_input.total,
            "controlnet": layouts.controlnet_input.total, "controlnet_output": layouts.controlnet_output.total,
            "contactnet_input": layouts.contactnet_input.total, "contactnet_output": layouts.contactnet_output.total,
            **{b: layouts.posenet_input.size(b) for b in layouts.posenet_input.names}}


def _checked(path: Path, arrays: dict[str, np.ndarray], widths: Mapping[str, int], rows: Mapping[str, int]
             ) -> dict[str, np.ndarray]:
    """Each array with ``rows[name]`` rows of ``widths[name]`` finite values (flags: rows only)."""
    out = {}
    for name, a in arrays.items():
        want = (rows[name], widths[name]) if name in widths else (rows[name],)
        if a.shape != want:
            raise InputError(f"{path}: {name} has shape {a.shape}, the layout needs {want}")
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            row = int(np.argwhere(~np.isfinite(a))[0][0])
            raise InputError(f"{path}: {name} has a non-finite value at row {row}")
        out[name] = a
    return out


# ---- datasets ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Samples:
    """Training samples as tensors of equal first dimension (raw, not normalised), by name."""

    tensors: dict[str, torch.Tensor]

    def __len__(self) -> int:
        return len(next(iter(self.tensors.values())))

    def to(self, device: str | torch.device) -> Samples:
        return Samples({k: v.to(device) for k, v in self.tensors.items()})

    def take(self, index: torch.Tensor) -> dict[str, torch.Tensor]:
        return {k: v[index] for k, v in self.tensors.items()}


def _stack(parts: dict[str, list[np.ndarray]], widths: dict[str, int]) -> Samples:
    out = {}
    for name, chunks in parts.items():
        empty = np.zeros((0, *([widths[name]] if name in widths else [])), np.float32)
        out[name] = torch.from_numpy(np.ascontiguousarray(np.concatenate(chunks) if chunks else empty))
    return Samples(out)


def posenet_pairs(features: FeatureFolder, split: str) -> Samples:
    """x (N x posenet input), gating (N x gating input) -> y (N x PoseNet output), the valid pairs."""
    layouts, widths = features.layouts, _widths(features.layouts)
    blocks = layouts.posenet_input.names
    parts: dict[str, list[np.ndarray]] = {"x": [], "gating": [], "y": []}
    for path in features.files(split):
        a = _read_arrays(path, (*blocks, "gating_input", "posenet_output", "pair_valid"))
        frames = len(a[blocks[0]])
        if frames < 1:
            raise InputError(f"{path}: a sequence without frames")
        a = _checked(path, a, widths, {**{b: frames for b in blocks}, "gating_input": frames - 1,
                                       "posenet_output": frames - 1, "pair_valid": frames - 1})
        keep = a["pair_valid"].astype(bool)
        x = layouts.posenet_input.join({b: a[b][:-1] for b in blocks})
        parts["x"].append(x[keep].astype(np.float32))
        parts["gating"].append(a["gating_input"][keep].astype(np.float32))
        parts["y"].append(a["posenet_output"][keep].astype(np.float32))
    return _stack(parts, {"x": widths["posenet_input"], "gating": widths["gating_input"],
                          "y": widths["posenet_output"]})


def window_starts(pair_valid: np.ndarray, frames: int, stride: int) -> np.ndarray:
    """The first pair of every window of ``frames`` consecutive valid pairs: windows start at each
    run of valid pairs' first pair and every ``stride`` pairs after it while they fit in the run."""
    valid = np.asarray(pair_valid, bool)
    edges = np.diff(np.concatenate([[0], valid.astype(np.int8), [0]]))
    starts = []
    for begin, end in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
        starts.extend(range(int(begin), int(end) - frames + 1, stride))
    return np.asarray(starts, dtype=np.int64)


def controlnet_windows(features: FeatureFolder, split: str, *, frames: int, stride: int) -> Samples:
    """x (N x frames x ControlNet input) -> y (N x frames x ControlNet output), windows of valid pairs."""
    widths = _widths(features.layouts)
    parts: dict[str, list[np.ndarray]] = {"x": [], "y": []}
    for path in features.files(split):
        a = _read_arrays(path, ("controlnet", "controlnet_output", "pair_valid"))
        count = len(a["controlnet"])
        if count < 1:
            raise InputError(f"{path}: a sequence without frames")
        a = _checked(path, a, widths, {"controlnet": count, "controlnet_output": count - 1, "pair_valid": count - 1})
        starts = window_starts(a["pair_valid"], frames, stride)
        if len(starts) == 0:
            log.info("%s: no run of %d valid pairs: no ControlNet window", path, frames)
            continue
        index = starts[:, None] + np.arange(frames)
        parts["x"].append(a["controlnet"][index].astype(np.float32))
        parts["y"].append(a["controlnet_output"][index].astype(np.float32))
    samples = {}
    for name, width in (("x", widths["controlnet"]), ("y", widths["controlnet_output"])):
        chunks = parts[name]
        samples[name] = torch.from_numpy(np.concatenate(chunks) if chunks else np.zeros((0, frames, width), np.float32))
    return Samples(samples)


def contactnet_pairs(features: FeatureFolder, split: str) -> Samples:
    """x (P x ContactNet input) -> y (P x 6) with mask (P x 6: the values of the hands with a contact);
    a pair where neither hand has a contact (a seated segment without one) is left out, counted on
    the log: the masked loss would learn nothing from it but the KL term."""
    layouts, widths = features.layouts, _widths(features.layouts)
    value_mask = _hand_value_mask(layouts)
    parts: dict[str, list[np.ndarray]] = {"x": [], "y": [], "mask": []}
    dropped = 0
    for path in features.files(split):
        a = _read_arrays(path, ("contactnet_input", "contactnet_output", "contactnet_mask"))
        pairs = len(a["contactnet_input"])
        a = _checked(path, a, {**widths, "contactnet_mask": value_mask.shape[0]},
                     {"contactnet_input": pairs, "contactnet_output": pairs, "contactnet_mask": pairs})
        keep = a["contactnet_mask"].any(axis=1)
        dropped += int((~keep).sum())
        parts["x"].append(a["contactnet_input"][keep].astype(np.float32))
        parts["y"].append(a["contactnet_output"][keep].astype(np.float32))
        parts["mask"].append(a["contactnet_mask"][keep].astype(np.float32) @ value_mask)
    if dropped:
        log.warning("%s split: %d ContactNet pairs without a hand contact left out (no point to learn)", split,
                    dropped)
    return _stack(parts, {"x": widths["contactnet_input"], "y": widths["contactnet_output"],
                          "mask": widths["contactnet_output"]})


def _hand_value_mask(layouts: CouchLayouts) -> np.ndarray:
    """(hands x outputs) 1 where an output value belongs to the hand (contactnet_mask's columns: right, left)."""
    out = layouts.contactnet_output
    hands = [b.name for b in out.block("targets").parts.blocks]
    mask = np.zeros((len(hands), out.total), np.float32)
    for i, hand in enumerate(hands):
        mask[i, out.slice(f"targets.{hand}")] = 1.0
    return mask


def load_samples(features: FeatureFolder, network: str, split: str, config: CouchConfig,
                 settings: TrainSettings) -> Samples:
    if network == "posenet":
        return posenet_pairs(features, split)
    if network == "controlnet":
        return controlnet_windows(features, split, frames=config.controlnet.sequence_frames,
                                  stride=settings.window_stride)
    if network == "contactnet":
        return contactnet_pairs(features, split)
    raise UsageError(f"network must be one of {', '.join(NETWORK_NAMES)}, not {network!r}")


def set_normalisation(model: nn.Module, stats: Mapping[str, np.ndarray]) -> None:
    """The train split's statistics (stats.npz) into ``model``'s buffers."""
    if isinstance(model, PoseNet):
        model.set_normalisation(stats["posenet_input_mean"], stats["posenet_input_std"], stats["posenet_output_mean"],
                                stats["posenet_output_std"], gating_mean=stats["gating_input_mean"],
                                gating_std=stats["gating_input_std"])
    elif isinstance(model, ControlNet):
        model.set_normalisation(stats["controlnet_input_mean"], stats["controlnet_input_std"],
                                stats["controlnet_output_mean"], stats["controlnet_output_std"])
    elif isinstance(model, ContactNet):
        model.set_normalisation(stats["contactnet_input_mean"], stats["contactnet_input_std"],
                                stats["contactnet_output_mean"], stats["contactnet_output_std"])
    else:
        raise UsageError(f"set_normalisation needs a COUCH network, not {type(model).__name__}")


# ---- batches and losses ------------------------------------------------------------------------------
class Batches:
    """Mini-batches of ``samples`` (already on the training device): shuffled by ``generator`` (a CPU
    torch.Generator) when given, else in order; the last batch may be smaller."""

    def __init__(self, samples: Samples, batch_size: int, generator: torch.Generator | None = None) -> None:
        if batch_size < 1:
            raise UsageError(f"batch size must be >= 1, not {batch_size}")
        self.samples, self.batch_size, self.generator = samples, batch_size, generator

    def __len__(self) -> int:
        return math.ceil(len(self.samples) / self.batch_size)

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        n = len(self.samples)
        order = torch.randperm(n, generator=self.generator) if self.generator is not None else torch.arange(n)
        device = next(iter(self.samples.tensors.values())).device
        for start in range(0, n, self.batch_size):
            yield self.samples.take(order[start:start + self.batch_size].to(device))


def contactnet_losses(model: ContactNet, batch: Mapping[str, torch.Tensor], *,
                      noise: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """The VAE loss with the reconstruction only on the masked values: squared error summed over a
    pair's masked values and KL summed over z, both averaged over the batch (as ContactNet.loss)."""
    condition, target = model.normalise_input(batch["x"]), model.normalise_output(batch["y"])
    out = model(condition, target, noise=noise)
    reconstruction = ((out.reconstruction - target).pow(2) * batch["mask"]).sum(dim=-1).mean()
    kl = (-0.5 * (1 + out.logvar - out.mu.pow(2) - out.logvar.exp()).sum(dim=-1)).mean()
    return {"loss": reconstruction + model.config.kl_weight * kl, "reconstruction": reconstruction, "kl": kl}


def controlnet_losses(model: ControlNet, batch: Mapping[str, torch.Tensor], *, teacher_forcing: float,
                      generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """The ControlNet loss over a batch of windows rolled out with scheduled sampling; ``fed_back``
    the share of frames whose trajectories were the model's own (not a loss: no gradient)."""
    rollout = scheduled_rollout(model, model.normalise_input(batch["x"]), teacher_forcing=teacher_forcing,
                                generator=generator)
    loss = model.loss(rollout.prediction, model.normalise_output(batch["y"]))
    return {"loss": loss, "fed_back": rollout.own.float().mean()}


def posenet_losses(model: PoseNet, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    out = model(model.normalise_input(batch["x"]), model.normalise_gating(batch["gating"]))
    return {"loss": model.loss(out.prediction, model.normalise_output(batch["y"]))}


def batch_losses(model: nn.Module, batch: Mapping[str, torch.Tensor], *, teacher_forcing: float = 1.0,
                 generator: torch.Generator | None = None, noise_generator: torch.Generator | None = None
                 ) -> dict[str, torch.Tensor]:
    """The losses of one batch for whichever network ``model`` is (``loss`` is the one optimised)."""
    if isinstance(model, PoseNet):
        return posenet_losses(model, batch)
    if isinstance(model, ControlNet):
        return controlnet_losses(model, batch, teacher_forcing=teacher_forcing, generator=generator)
    if isinstance(model, ContactNet):
        noise = None
        if noise_generator is not None:
            noise = torch.randn((len(batch["x"]), model.config.latent_size), generator=noise_generator).to(
                batch["x"].device)
        return contactnet_losses(model, batch, noise=noise)
    raise UsageError(f"batch_losses needs a COUCH network, not {type(model).__name__}")


def train_step(model: nn.Module, batch: Mapping[str, torch.Tensor], optimiser: torch.optim.Optimizer, *,
               teacher_forcing: float = 1.0, generator: torch.Generator | None = None) -> dict[str, float]:
    """One optimiser step on ``batch``; returns its losses (before the step) as floats."""
    model.train()
    optimiser.zero_grad(set_to_none=True)
    losses = batch_losses(model, batch, teacher_forcing=teacher_forcing, generator=generator)
    if not torch.isfinite(losses["loss"]):
        raise UsageError(f"{type(model).__name__}: the training loss is {float(losses['loss'])}: training diverged "
                         "(a lower learning rate, or check the features)")
    losses["loss"].backward()
    optimiser.step()
    return {k: float(v.detach()) for k, v in losses.items()}


def _mean(total: dict[str, float], count: int) -> dict[str, float]:
    return {k: v / count for k, v in total.items()}


def train_epoch(model: nn.Module, loader: Batches, optimiser: torch.optim.Optimizer, scheduler=None, *,
                teacher_forcing: float = 1.0, generator: torch.Generator | None = None,
                on_step: Callable[[dict[str, float]], None] | None = None) -> dict[str, float]:
    """One pass over ``loader``: a step per batch, then one ``scheduler`` step (the learning rate is
    decayed per epoch). Returns the sample-weighted mean of every loss over the epoch."""
    total: dict[str, float] = {}
    count = 0
    for batch in loader:
        n = len(batch["x"])
        losses = train_step(model, batch, optimiser, teacher_forcing=teacher_forcing, generator=generator)
        for k, v in losses.items():
            total[k] = total.get(k, 0.0) + v * n
        count += n
        if on_step is not None:
            on_step(losses)
    if count == 0:
        raise UsageError(f"{type(model).__name__}: no training samples")
    if scheduler is not None:
        scheduler.step()
    return _mean(total, count)


@torch.no_grad()
def evaluate(model: nn.Module, loader: Batches, *, seed: int = 0) -> dict[str, float] | None:
    """The mean losses over ``loader`` in eval mode (no dropout): the ControlNet with every frame's
    trajectories fed back (as at run time), the ContactNet's noise from ``seed`` (the same draws each
    epoch, so epochs compare). None when there is nothing to evaluate."""
    was_training = model.training
    model.eval()
    device = next(iter(loader.samples.tensors.values())).device
    noise = torch.Generator().manual_seed(seed)
    draws = torch.Generator(device=device).manual_seed(seed)  # teacher forcing 0 draws nothing that matters
    total: dict[str, float] = {}
    count = 0
    try:
        for batch in loader:
            n = len(batch["x"])
            losses = batch_losses(model, batch, teacher_forcing=0.0, generator=draws, noise_generator=noise)
            for k, v in losses.items():
                total[k] = total.get(k, 0.0) + float(v) * n
            count += n
    finally:
        model.train(was_training)
    return _mean(total, count) if count else None


# ---- runs --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TrainingRun:
    """What a run did: the checkpoint, the settings and config, the per-epoch history (of the whole
    run, resumed epochs included), samples, epochs done in this call and their seconds;
    ``samples_per_s`` counts training samples over this call's wall time (validation and
    checkpoints included)."""

    checkpoint: Path
    network: str
    config: CouchConfig
    settings: TrainSettings
    history: tuple[dict[str, float], ...]
    train_samples: int
    test_samples: int
    epochs_run: int
    seconds: float
    samples_per_s: float
    device: str
    seed: int
    finished: bool
    initialised_from: NetworkRun | None = None  # a fine-tune's start (TrainingState.initialised_from)


@contextlib.contextmanager
def deterministic(enabled: bool):
    """torch.use_deterministic_algorithms inside the block (CPU runs), the previous setting after it."""
    before = torch.are_deterministic_algorithms_enabled()
    if enabled:
        torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before)


def _optimiser(model: nn.Module, settings: TrainSettings) -> tuple[torch.optim.Optimizer, object | None]:
    optimiser = torch.optim.Adam(model.parameters(), lr=settings.lr)
    scheduler = None
    if settings.final_lr is not None:
        scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, T_max=settings.epochs,
                                                               eta_min=settings.final_lr)
    return optimiser, scheduler


def _stored_settings(ckpt: Checkpoint, network: str) -> TrainSettings:
    stored = ckpt.metadata["optimisers"].get(network)
    if stored is None or ckpt.training is None or ckpt.metadata["rng"] is None:
        raise InputError(f"{ckpt.path}: not a resumable {network} checkpoint (no optimiser, training or RNG state)")
    if ckpt.training.settings is None:
        raise InputError(f"{ckpt.path}: its training state carries no training settings")
    settings = TrainSettings.from_dict(ckpt.training.settings, f"{ckpt.path} training settings")
    if settings.network != network:
        raise InputError(f"{ckpt.path}: trains {settings.network}, not {network}")
    return settings


def _resolve_device(device: str | None) -> torch.device:
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device not in ("cpu", "cuda"):
        raise UsageError(f"device must be cpu or cuda, not {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: torch sees no CUDA device here")
    return torch.device(device)


def train_network(data: str | Path, out: str | Path, network: str, *, config: CouchConfig | None = None,
                  settings: TrainSettings | None = None, resume: str | Path | None = None,
                  init: str | Path | None = None, seed: int = 0,
                  device: str | None = None, stop_after: int | None = None,
                  on_step: Callable[[dict[str, float]], None] | None = None,
                  on_epoch: Callable[[int, tuple[dict[str, float], ...], TrainSettings], None] | None = None,
                  on_start: Callable[[int, int, int], None] | None = None) -> TrainingRun:
    """Train ``network`` on the features in ``data``, checkpointing to ``out`` after every epoch.

    A fresh run uses ``config`` (default the paper's), ``settings`` (default TrainSettings.paper)
    and ``seed``. With ``resume`` the checkpoint's config, settings, seed, optimiser, scheduler and
    RNG states continue the run (``settings``, when given, must equal the stored ones; the data
    must be the same: its stats.npz's sha256). With ``init`` (a fine-tune) the network's weights and
    normalisation come from that checkpoint and a new run starts from them: new optimiser, schedule
    (``settings``) and seed; its config for the network must be ``config``'s (None takes the
    checkpoint's). The batches are normalised with the checkpoint's statistics, as the weights learnt
    them, on features of any data with the same layout (another dataset's own statistics are not
    used); the run's TrainingState records the start's run (``initialised_from``). ``stop_after``
    ends this call after that many epochs (resumable). ``on_start(first epoch, epochs, batches per
    epoch)``, ``on_step(losses)`` and ``on_epoch(epoch, history so far, settings)`` report progress."""
    if network not in NETWORK_NAMES:
        raise UsageError(f"network must be one of {', '.join(NETWORK_NAMES)}, not {network!r}")
    if stop_after is not None and stop_after < 1:
        raise UsageError(f"stop_after must be >= 1, not {stop_after}")
    if resume is not None and init is not None:
        raise UsageError("resume continues a run and init starts a new one from a checkpoint's weights: give one")
    out, torch_device = Path(out), _resolve_device(device)
    ckpt = load_checkpoint(resume, networks=[network]) if resume is not None else None
    start, start_run = _initial_network(init, network, config) if init is not None else (None, None)
    if start is not None:
        config = start.config if config is None else config
    if ckpt is not None:
        stored = _stored_settings(ckpt, network)
        if settings is not None and settings != stored:
            raise UsageError(f"{resume}: the run was started with {stored.to_dict()}; these settings differ "
                             f"({settings.to_dict()}): a resumed run keeps its settings")
        config, settings, seed = ckpt.config, stored, ckpt.training.seed if ckpt.training.seed is not None else seed
    config = config if config is not None else CouchConfig.paper()
    settings = settings if settings is not None else TrainSettings.paper(network)
    if settings.network != network:
        raise UsageError(f"the settings are for {settings.network}, not {network}")
    features = open_features(data, config)
    if ckpt is not None and ckpt.provenance != features.provenance:
        raise InputError(f"{resume}: trained on other features ({ckpt.provenance and ckpt.provenance.to_dict()}) "
                         f"than {features.root} ({features.provenance.to_dict()})")

    if start is not None:
        _note_other_statistics(init, start.networks[network], features.stats)
    train = load_samples(features, network, "train", config, settings).to(torch_device)
    test = load_samples(features, network, "test", config, settings).to(torch_device)
    if len(train) == 0:
        what = {"posenet": "valid pair", "controlnet": f"window of {config.controlnet.sequence_frames} valid pairs",
                "contactnet": "ContactNet pair (a seated segment with a hand contact)"}[network]
        raise InputError(f"{features.root}: the train split has no {what} to train the {network} on")
    if len(test) == 0:
        log.warning("%s: the test split has no %s sample: no validation loss", features.root, network)

    with deterministic(torch_device.type == "cpu"):
        return _run(features, out, network, config, settings, ckpt, seed, torch_device, train, test, stop_after,
                    on_step, on_epoch, on_start,
                    (start.networks[network], start_run) if start is not None else None)


def _initial_network(init: str | Path, network: str, config: CouchConfig | None) -> tuple[Checkpoint, NetworkRun]:
    """The start of a fine-tune and its run (a start whose training is not on record is refused:
    the fine-tune's own would be unknown)."""
    start = load_checkpoint(init, networks=[network])
    run = network_run(start, network)
    if config is not None and (getattr(config, network) != getattr(start.config, network)
                               or config.phases != start.config.phases):
        raise UsageError(f"{init}: its {network} is {getattr(start.config, network).to_dict()} with "
                         f"{start.config.phases} phases, not the requested {getattr(config, network).to_dict()} with "
                         f"{config.phases} phases: start from a checkpoint of the same sizes")
    return start, run


def _note_other_statistics(init: str | Path, model: nn.Module, stats: Mapping[str, np.ndarray]) -> None:
    """Log where the features' statistics differ from the ones the start's weights learnt with: the
    fine-tune keeps the start's (the batches are normalised by the module's own buffers)."""
    probe = copy.deepcopy(model)
    set_normalisation(probe, stats)
    theirs = dict(probe.named_buffers())
    differ = [name for name, value in model.named_buffers()
              if not torch.allclose(value, theirs[name], rtol=1e-3, atol=1e-6)]  # fp16-stored files round at 5e-4
    if differ:
        log.info("%s: these features' statistics differ from the ones its weights learnt with (%s); the fine-tune "
                 "keeps the checkpoint's normalisation", init, ", ".join(differ))


def _run(features, out, network, config, settings, ckpt, seed, device, train, test, stop_after, on_step, on_epoch,
         on_start, initial: tuple[nn.Module, NetworkRun] | None = None) -> TrainingRun:
    shuffle = torch.Generator().manual_seed(seed + 1)
    sampling = torch.Generator(device=device).manual_seed(seed + 2)
    if ckpt is None:
        torch.manual_seed(seed)
        if initial is None:
            model = NETWORK_CLASSES[network](getattr(config, network), config.layouts())
            set_normalisation(model, features.stats)
        else:
            model = initial[0]
        model.to(device).train()
        optimiser, scheduler = _optimiser(model, settings)
        state = TrainingState(0, settings.epochs, seed, (), 0.0, _forcing(network, config, 0), settings.to_dict(),
                              initialised_from=initial[1] if initial is not None else None)
    else:
        model = ckpt.networks[network].to(device).train()
        optimiser, scheduler = _optimiser(model, settings)
        ckpt.restore(optimisers={network: optimiser}, schedulers={network: scheduler} if scheduler else None,
                     rng=True, generators={"shuffle": shuffle, "sampling": sampling})
        state = ckpt.training
    loader = Batches(train, settings.batch_size, shuffle)
    validation = Batches(test, settings.batch_size)
    first = state.epoch
    last = settings.epochs if stop_after is None else min(settings.epochs, first + stop_after)
    if on_start is not None:
        on_start(first, last, len(loader))
    run_start, run_samples, history = time.perf_counter(), 0, list(state.loss_history)
    for epoch in range(first, last):
        started = time.perf_counter()
        forcing = _forcing(network, config, epoch)
        lr = optimiser.param_groups[0]["lr"]
        losses = train_epoch(model, loader, optimiser, scheduler, teacher_forcing=1.0 if forcing is None else forcing,
                             generator=sampling, on_step=on_step)
        val = evaluate(model, validation, seed=seed)
        seconds = time.perf_counter() - started
        record = {**{f"train_{k}": v for k, v in losses.items()},
                  **{f"val_{k}": v for k, v in (val or {}).items()}, "lr": lr, "seconds": seconds}
        if forcing is not None:
            record["teacher_forcing"] = forcing
        history.append(record)
        run_samples += len(train)
        state = TrainingState(epoch + 1, settings.epochs, seed, tuple(history), state.elapsed_s + seconds,
                              _forcing(network, config, epoch + 1), settings.to_dict(), state.initialised_from)
        save_checkpoint(out, {network: model}, config=config, optimisers={network: optimiser},
                        schedulers={network: scheduler} if scheduler else None, training=state,
                        provenance=features.provenance, generators={"shuffle": shuffle, "sampling": sampling})
        if on_epoch is not None:
            on_epoch(epoch, tuple(history), settings)
    seconds = time.perf_counter() - run_start
    if last == first:  # a resumed run that was already complete: ``out`` still gets the checkpoint
        save_checkpoint(out, {network: model}, config=config, optimisers={network: optimiser},
                        schedulers={network: scheduler} if scheduler else None, training=state,
                        provenance=features.provenance, generators={"shuffle": shuffle, "sampling": sampling})
    return TrainingRun(out, network, config, settings, tuple(history), len(train), len(test), last - first, seconds,
                       run_samples / seconds if seconds > 0 else 0.0, str(device), seed,
                       state.epoch == settings.epochs, state.initialised_from)


def _forcing(network: str, config: CouchConfig, epoch: int) -> float | None:
    return teacher_forcing_probability(epoch, config.controlnet) if network == "controlnet" else None


def small_config(phases: str) -> CouchConfig:
    """A tiny config for smoke runs (every layer a few units wide, 2 experts, an LSTM of 16): the
    paper's structure at a size that trains in seconds on a CPU; not a model to use."""
    return CouchConfig(
        ContactNetConfig(condition_hidden=(32, 16), posterior_hidden=(16,), decoder_hidden=(16,)),
        ControlNetConfig(pose_hidden=(16,), control_hidden=(16,), lstm_hidden=16, lstm_layers=2),
        PoseNetConfig(encoder_jt=(16,), encoder_g=(8,), encoder_e=(8,), encoder_i=(8,), encoder_c=(8,),
                      gating_hidden=(8,), expert_hidden=(32,), experts=2),
        phases)


"""Checkpoints of the COUCH networks: one safetensors file holding one or several networks.

Why safetensors: a checkpoint is read back from disk, perhaps from someone else; a pickle can run
code when it is loaded, a safetensors file is only tensors and a str -> str header, so loading never
unpickles anything.

A file holds:
- tensors ``<network>/<state-dict key>`` for every network present ("contactnet", "controlnet",
  "posenet"), their normalisation statistics included (synth.networks keeps them as buffers);
- ``optim/<network>/<parameter index>/<state key>``: an optimiser's per-parameter tensors, where
  one was saved; ``rng/torch`` (and ``rng/cuda/<i>``, ``rng/generator/<name>``): torch RNG states;
- metadata ``couch``, one JSON object: ``format`` = FORMAT, the CouchConfig, the feature layout's
  version and fingerprint, the networks present, the storage dtype, the data's provenance, the
  training state (epoch, epochs planned, seed, loss history, elapsed seconds, scheduled-sampling
  state, the training settings), the optimisers' non-tensor state (param_groups: lr, betas, ...), the schedulers' state and
  the python and numpy RNG states, and ``runs``: for a file assembled from several training runs (a
  shipped set, `cli.py model pack`), per network the final state, data and checkpoint sha256 of the
  run it came from. One metadata key, not several: safetensors writes its metadata
  keys in no fixed order, and one key keeps a saved file byte for byte reproducible.

A checkpoint of another layout version or fingerprint, a file that is not ours, missing or extra
tensors, a config that does not parse or shapes that do not match are refused (InputError naming
the file). Saving and loading round-trip every tensor and the metadata bit for bit; with
``dtype="float16"`` (for a shipped model) the parameters are stored in half precision and cast back
to float32 on loading, while the normalisation statistics stay float32 (a std near the floor of
1e-6 or a large mean would lose most of its digits in half precision).

Metadata JSON uses Python's json, which writes non-finite floats as NaN / Infinity, so that a
plateau scheduler's ``best = inf`` or a diverged loss round-trips instead of failing the save.
"""
from __future__ import annotations

import json
import math
import random
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save as safetensors_bytes
from torch import nn

from core.errors import InputError, UsageError
from core.files import atomic_output, file_sha256
from synth.layout import FINGERPRINTS, CouchLayouts, layouts_for
from synth.networks import ContactNet, ControlNet, CouchConfig, CouchNetworks, PoseNet

FORMAT = "couch-checkpoint-2"  # 2: TrainingState.settings (1 kept them in Adam's parameter group)
METADATA_KEY = "couch"  # the safetensors metadata key that holds the checkpoint's JSON
NETWORK_CLASSES: dict[str, type[nn.Module]] = {"contactnet": ContactNet, "controlnet": ControlNet,
                                               "posenet": PoseNet}
DTYPES = {"float32": torch.float32, "float16": torch.float16}
_SHA256 = re.compile(r"[0-9a-f]{64}")


# ---- the training state and the data's provenance ------------------------------------------------
def _strict_keys(cls, data, where: str, optional: tuple[str, ...] = ()) -> None:
    """Exactly ``cls``'s fields as keys; ``optional`` ones (added after files were written without
    them) may be missing."""
    if not isinstance(data, Mapping):
        raise UsageError(f"{where}: a {cls.__name__} must be a JSON object, not {type(data).__name__}")
    names = [f.name for f in fields(cls)]
    unknown, missing = sorted(set(data) - set(names)), [n for n in names if n not in data and n not in optional]
    if unknown or missing:
        raise UsageError(f"{where}: {cls.__name__} has unknown keys {unknown or 'none'} and lacks "
                         f"{missing or 'none'} (keys: {', '.join(names)})")


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


@dataclass(frozen=True)
class TrainingState:
    """Where a training run stands: ``epoch`` epochs done of ``epochs`` planned, from ``seed``;
    ``loss_history`` one mapping of loss name -> value per epoch done; ``elapsed_s`` the training
    time so far; ``teacher_forcing`` ControlNet's scheduled-sampling probability for the next epoch
    (None for the other networks); ``settings`` how the run trains (synth.training.TrainSettings as
    JSON scalars: batch size, learning rates, ...; None where a file was saved outside a run), so a
    resumed run continues with the settings it started with; ``initialised_from`` the run whose weights a fine-tune
    started from (``NetworkRun``, with its own history), None for a run from new weights."""

    epoch: int
    epochs: int
    seed: int | None
    loss_history: tuple[Mapping[str, float], ...] = ()
    elapsed_s: float = 0.0
    teacher_forcing: float | None = None
    settings: Mapping[str, str | int | float | bool | None] | None = None
    initialised_from: NetworkRun | None = None

    def __post_init__(self) -> None:
        if self.initialised_from is not None and not isinstance(self.initialised_from, NetworkRun):
            raise UsageError(f"TrainingState.initialised_from must be a NetworkRun or None, not "
                             f"{type(self.initialised_from).__name__}")
        if not _is_int(self.epochs) or self.epochs < 0:
            raise UsageError(f"TrainingState.epochs must be an integer >= 0, not {self.epochs!r}")
        if not _is_int(self.epoch) or not 0 <= self.epoch <= max(self.epochs, 0):
            raise UsageError(f"TrainingState.epoch must be an integer in [0, {self.epochs}], not {self.epoch!r}")
        if self.seed is not None and not _is_int(self.seed):
            raise UsageError(f"TrainingState.seed must be an integer or None, not {self.seed!r}")
        if not isinstance(self.loss_history, tuple) or not all(
                isinstance(e, Mapping) and all(isinstance(k, str) and _is_number(v) for k, v in e.items())
                for e in self.loss_history):
            raise UsageError("TrainingState.loss_history must be a tuple of {loss name: number} mappings")
        if not _is_number(self.elapsed_s) or not math.isfinite(self.elapsed_s) or self.elapsed_s < 0:
            raise UsageError(f"TrainingState.elapsed_s must be a finite number >= 0, not {self.elapsed_s!r}")
        if self.teacher_forcing is not None and not (_is_number(self.teacher_forcing)
                                                     and 0.0 <= self.teacher_forcing <= 1.0):
            raise UsageError(f"TrainingState.teacher_forcing must be in [0, 1] or None, not {self.teacher_forcing!r}")
        if self.settings is not None and not (isinstance(self.settings, Mapping) and all(
                isinstance(k, str) and (v is None or isinstance(v, (str, int, float, bool)))
                for k, v in self.settings.items())):
            raise UsageError(f"TrainingState.settings must map names to JSON scalars or be None, not {self.settings!r}")

    def to_dict(self) -> dict:
        return {"epoch": self.epoch, "epochs": self.epochs, "seed": self.seed,
                "loss_history": [dict(e) for e in self.loss_history], "elapsed_s": self.elapsed_s,
                "teacher_forcing": self.teacher_forcing,
                "settings": dict(self.settings) if self.settings is not None else None,
                # only where there is one, so that code from before the field still reads a run from new weights
                **({"initialised_from": self.initialised_from.to_dict()} if self.initialised_from is not None else {})}

    @classmethod
    def from_dict(cls, data: Mapping, where: str = "training") -> TrainingState:
        _strict_keys(cls, data, where, optional=("initialised_from",))
        history = data["loss_history"]
        if not isinstance(history, list):
            raise UsageError(f"{where}: loss_history must be a list, not {history!r}")
        start = data.get("initialised_from")
        return cls(**{**data, "loss_history": tuple(dict(e) if isinstance(e, Mapping) else e for e in history),
                      "initialised_from": NetworkRun.from_dict(start, f"{where} initialised_from")
                      if start is not None else None})


@dataclass(frozen=True)
class DatasetProvenance:
    """The features a network was trained on: the dataset manifest's ``source`` and layout version,
    the sha256 of its statistics file (stats.npz) and the split's sizes."""

    source: str
    layout_version: str
    stats_sha256: str
    train_sequences: int
    test_sequences: int
    train_frames: int | None = None

    def __post_init__(self) -> None:
        for name in ("source", "layout_version"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise UsageError(f"DatasetProvenance.{name} must be a non-empty string, not {getattr(self, name)!r}")
        if not isinstance(self.stats_sha256, str) or not _SHA256.fullmatch(self.stats_sha256):
            raise UsageError(f"DatasetProvenance.stats_sha256 must be 64 lowercase hex digits, not {self.stats_sha256!r}")
        for name in ("train_sequences", "test_sequences", "train_frames"):
            value = getattr(self, name)
            if (value is not None or name != "train_frames") and not (_is_int(value) and value >= 0):
                raise UsageError(f"DatasetProvenance.{name} must be an integer >= 0, not {value!r}")

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, data: Mapping, where: str = "provenance") -> DatasetProvenance:
        _strict_keys(cls, data, where)
        return cls(**data)


@dataclass(frozen=True)
class NetworkRun:
    """How one network of an assembled file was trained: the final TrainingState of its run, the
    features it read and the sha256 of the run's checkpoint file."""

    training: TrainingState
    provenance: DatasetProvenance | None
    checkpoint_sha256: str

    def __post_init__(self) -> None:
        if not isinstance(self.training, TrainingState):
            raise UsageError(f"NetworkRun.training must be a TrainingState, not {type(self.training).__name__}")
        if self.provenance is not None and not isinstance(self.provenance, DatasetProvenance):
            raise UsageError(f"NetworkRun.provenance must be a DatasetProvenance or None, not {self.provenance!r}")
        if not isinstance(self.checkpoint_sha256, str) or not _SHA256.fullmatch(self.checkpoint_sha256):
            raise UsageError(f"NetworkRun.checkpoint_sha256 must be 64 lowercase hex digits, "
                             f"not {self.checkpoint_sha256!r}")

    def to_dict(self) -> dict:
        return {"training": self.training.to_dict(),
                "provenance": self.provenance.to_dict() if self.provenance is not None else None,
                "checkpoint_sha256": self.checkpoint_sha256}

    @classmethod
    def from_dict(cls, data: Mapping, where: str = "run") -> NetworkRun:
        _strict_keys(cls, data, where)
        provenance = data["provenance"]
        return cls(TrainingState.from_dict(data["training"], f"{where} training"),
                   DatasetProvenance.from_dict(provenance, f"{where} provenance") if provenance is not None else None,
                   data["checkpoint_sha256"])


# ---- saving --------------------------------------------------------------------------------------
def _as_dict(networks) -> dict[str, nn.Module]:
    if isinstance(networks, CouchNetworks):
        return {name: getattr(networks, name) for name in NETWORK_CLASSES}
    if not isinstance(networks, Mapping) or not networks:
        raise UsageError("save_checkpoint needs {network name: module} with at least one network")
    return dict(networks)


def _check_networks(networks: dict[str, nn.Module], config: CouchConfig) -> CouchLayouts:
    layouts = config.layouts()
    for name, module in networks.items():
        if name not in NETWORK_CLASSES:
            raise UsageError(f"unknown network {name!r} (networks: {', '.join(NETWORK_CLASSES)})")
        if type(module) is not NETWORK_CLASSES[name]:
            raise UsageError(f"network {name!r} must be a {NETWORK_CLASSES[name].__name__}, "
                             f"not {type(module).__name__}")
        if module.config != getattr(config, name):
            raise UsageError(f"network {name!r} was built with another config than the checkpoint's")
        if module.layouts.version != layouts.version or module.layouts.fingerprint() != layouts.fingerprint():
            raise UsageError(f"network {name!r} is laid out as {module.layouts.version}, the config as "
                             f"{layouts.version}")
    return layouts


def _cpu(t: torch.Tensor) -> torch.Tensor:
    return t.detach().to("cpu").contiguous().clone()


def _network_tensors(name: str, module: nn.Module, dtype: torch.dtype) -> dict[str, torch.Tensor]:
    buffers = {key for key, _ in module.named_buffers()}
    out = {}
    for key, tensor in module.state_dict().items():
        t = _cpu(tensor)
        if key not in buffers and t.is_floating_point() and t.dtype != dtype:
            cast = t.to(dtype)
            if not torch.isfinite(cast).all():
                raise UsageError(f"network {name!r} {key}: values beyond {dtype} range (max |x| {t.abs().max():.4g})")
            t = cast
        out[f"{name}/{key}"] = t
    return out


def _json_value(value, where: str):
    """``value`` as JSON-ready data (tuples become lists); UsageError naming ``where`` otherwise."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, float)):
        return value
    if isinstance(value, (list, tuple)):
        return [_json_value(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, Mapping):
        if not all(isinstance(k, str) for k in value):
            raise UsageError(f"{where}: a mapping with keys that are not strings cannot be stored")
        return {k: _json_value(v, f"{where}.{k}") for k, v in value.items()}
    raise UsageError(f"{where}: a {type(value).__name__} cannot be stored in a checkpoint's metadata")


def _optimiser_state(name: str, optimiser: torch.optim.Optimizer, module: nn.Module,
                     tensors: dict[str, torch.Tensor]) -> dict:
    own = {id(p) for p in module.parameters()}
    if not all(id(p) in own for group in optimiser.param_groups for p in group["params"]):
        raise UsageError(f"the optimiser of {name!r} optimises parameters that are not {name}'s")
    state = optimiser.state_dict()
    stored = {}
    for index, values in state["state"].items():
        entry = {"tensors": [], "values": {}}
        for key, value in values.items():
            if "/" in key:
                raise UsageError(f"optimiser state key {key!r} of {name!r} contains '/'")
            if isinstance(value, torch.Tensor):
                tensors[f"optim/{name}/{index}/{key}"] = _cpu(value)
                entry["tensors"].append(key)
            else:
                entry["values"][key] = _json_value(value, f"optimiser {name} state {index}.{key}")
        stored[str(index)] = entry
    groups = _json_value(state["param_groups"], f"optimiser {name} param_groups")
    return {"class": type(optimiser).__name__, "param_groups": groups, "state": stored}


def _rng_state(tensors: dict[str, torch.Tensor], generators: Mapping | None) -> dict:
    version, keys, gauss = random.getstate()
    kind, np_keys, pos, has_gauss, cached = np.random.get_state()
    tensors["rng/torch"] = torch.get_rng_state().clone()
    cuda = []
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng/cuda/{i}"] = s.cpu().clone()
            cuda.append(i)
    stored_generators = {}
    for gname, generator in (generators or {}).items():
        if not isinstance(gname, str) or "/" in gname or not gname:
            raise UsageError(f"generator name {gname!r} must be a non-empty string without '/'")
        if isinstance(generator, torch.Generator):
            tensors[f"rng/generator/{gname}"] = generator.get_state().clone()
            stored_generators[gname] = {"kind": "torch"}
        elif isinstance(generator, np.random.Generator):
            stored_generators[gname] = {"kind": "numpy",
                                        "state": _json_value(generator.bit_generator.state, f"generator {gname}")}
        else:
            raise UsageError(f"generator {gname!r} must be a torch.Generator or numpy Generator, "
                             f"not {type(generator).__name__}")
    return {"python": [version, list(keys), gauss],
            "numpy": {"kind": kind, "keys": [int(k) for k in np_keys], "pos": int(pos), "has_gauss": int(has_gauss),
                      "cached_gaussian": float(cached)},
            "cuda": cuda, "generators": stored_generators}


def save_checkpoint(path: str | Path, networks, *, config: CouchConfig,
                    optimisers: Mapping[str, torch.optim.Optimizer] | None = None,
                    schedulers: Mapping[str, object] | None = None,
                    training: TrainingState | None = None, provenance: DatasetProvenance | None = None,
                    generators: Mapping[str, torch.Generator | np.random.Generator] | None = None,
                    dtype: str = "float32", runs: Mapping[str, NetworkRun] | None = None) -> Path:
    """Write ``networks`` ({name: module} or a CouchNetworks) and their state to ``path`` atomically.

    ``optimisers`` and ``schedulers`` are keyed by network name. With ``training`` (a resumable run)
    the global python, numpy and torch (and CUDA) RNG states are stored too, with ``generators``
    ({name: torch or numpy generator}) the run's own; ``Checkpoint.restore`` puts them back.
    ``dtype="float16"`` stores the parameters in half precision (a shipped model; no training state).
    ``runs`` ({name: NetworkRun}) records where each network of an assembled file was trained.
    """
    path = Path(path)
    if not isinstance(config, CouchConfig):
        raise UsageError(f"save_checkpoint needs a CouchConfig, not {type(config).__name__}")
    if dtype not in DTYPES:
        raise UsageError(f"checkpoint dtype must be one of {', '.join(DTYPES)}, not {dtype!r}")
    if training is not None and not isinstance(training, TrainingState):
        raise UsageError(f"training must be a TrainingState, not {type(training).__name__}")
    if provenance is not None and not isinstance(provenance, DatasetProvenance):
        raise UsageError(f"provenance must be a DatasetProvenance, not {type(provenance).__name__}")
    if runs is not None and not all(isinstance(r, NetworkRun) for r in runs.values()):
        raise UsageError("runs must map network names to NetworkRun")
    if generators and training is None:
        raise UsageError("generators are stored with a training state only (a resumable run)")
    modules = _as_dict(networks)
    layouts = _check_networks(modules, config)
    if provenance is not None and provenance.layout_version != layouts.version:
        raise UsageError(f"the training data is laid out as {provenance.layout_version}, the networks as "
                         f"{layouts.version}")
    for what, given in (("optimisers", optimisers), ("schedulers", schedulers), ("runs", runs)):
        extra = sorted(set(given or {}) - set(modules))
        if extra:
            raise UsageError(f"{what} for networks not saved: {', '.join(extra)} (saved: {', '.join(modules)})")

    tensors: dict[str, torch.Tensor] = {}
    for name, module in modules.items():
        tensors.update(_network_tensors(name, module, DTYPES[dtype]))
    stored_optimisers = {name: _optimiser_state(name, opt, modules[name], tensors)
                         for name, opt in (optimisers or {}).items()}
    stored_schedulers = {name: {"class": type(s).__name__,
                                "state": _json_value(s.state_dict(), f"scheduler {name}")}
                         for name, s in (schedulers or {}).items()}
    meta = {
        "format": FORMAT,
        "networks": list(modules),
        "config": config.to_dict(),
        "layout_version": layouts.version,
        "layout_fingerprint": layouts.fingerprint(),
        "dtype": dtype,
        "provenance": provenance.to_dict() if provenance is not None else None,
        "training": training.to_dict() if training is not None else None,
        "optimisers": stored_optimisers,
        "schedulers": stored_schedulers,
        "rng": _rng_state(tensors, generators) if training is not None else None,
        "runs": {name: run.to_dict() for name, run in (runs or {}).items()},
    }
    data = safetensors_bytes(tensors, metadata={METADATA_KEY: json.dumps(meta)})
    with atomic_output(path, "wb") as handle:
        handle.write(data)
    return path


# ---- loading -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint: its config, the networks it holds built with their state (in eval mode:
    call ``.train()`` to resume training), the layout, the provenance and training state, and the
    whole parsed metadata. ``restore`` puts optimiser, scheduler and RNG state back."""

    path: Path
    config: CouchConfig
    networks: dict[str, nn.Module]
    layout_version: str
    layout_fingerprint: str
    dtype: str
    training: TrainingState | None
    provenance: DatasetProvenance | None
    metadata: dict
    runs: dict[str, NetworkRun] = field(default_factory=dict)
    _tensors: dict[str, torch.Tensor] = field(repr=False, default_factory=dict)

    def restore(self, *, optimisers: Mapping[str, torch.optim.Optimizer] | None = None,
                schedulers: Mapping[str, object] | None = None, rng: bool = False,
                generators: Mapping[str, torch.Generator | np.random.Generator] | None = None) -> None:
        """Load the saved state into the given optimisers and schedulers (keyed by network name,
        built on this checkpoint's networks as before saving); with ``rng`` the global python, numpy
        and torch RNG states, and each of ``generators`` from its saved state."""
        for name, optimiser in (optimisers or {}).items():
            self._restore_optimiser(name, optimiser)
        for name, scheduler in (schedulers or {}).items():
            stored = self.metadata["schedulers"].get(name)
            if stored is None:
                raise UsageError(f"{self.path}: holds no scheduler state for {name!r}")
            if stored["class"] != type(scheduler).__name__:
                raise UsageError(f"{self.path}: the scheduler of {name!r} was a {stored['class']}, "
                                 f"not a {type(scheduler).__name__}")
            scheduler.load_state_dict(stored["state"])
        if rng or generators:
            self._restore_rng(rng, generators or {})

    def _restore_optimiser(self, name: str, optimiser: torch.optim.Optimizer) -> None:
        stored = self.metadata["optimisers"].get(name)
        if stored is None:
            raise UsageError(f"{self.path}: holds no optimiser state for {name!r} "
                             f"(it has {', '.join(self.metadata['optimisers']) or 'none'})")
        if stored["class"] != type(optimiser).__name__:
            raise UsageError(f"{self.path}: the optimiser of {name!r} was a {stored['class']}, "
                             f"not a {type(optimiser).__name__}")
        if len(stored["param_groups"]) != len(optimiser.param_groups):
            raise UsageError(f"{self.path}: the optimiser of {name!r} had {len(stored['param_groups'])} parameter "
                             f"groups, this one has {len(optimiser.param_groups)}")
        groups = []
        for saved, current in zip(stored["param_groups"], optimiser.param_groups):
            # JSON turned tuples (Adam's betas) into lists: give them back the type the optimiser uses
            groups.append({k: tuple(v) if isinstance(v, list) and isinstance(current.get(k), tuple) else v
                           for k, v in saved.items()})
        state = {}
        for index, entry in stored["state"].items():
            values = dict(entry["values"])
            values.update({key: self._tensors[f"optim/{name}/{index}/{key}"].clone() for key in entry["tensors"]})
            state[int(index)] = values
        try:
            optimiser.load_state_dict({"state": state, "param_groups": groups})
        except (ValueError, KeyError) as error:
            raise UsageError(f"{self.path}: the optimiser state of {name!r} does not fit this optimiser ({error})") \
                from None

    def _restore_rng(self, rng: bool, generators: Mapping) -> None:
        stored = self.metadata["rng"]
        if stored is None:
            raise UsageError(f"{self.path}: holds no RNG state (it was not saved with a training state)")
        if rng:
            version, keys, gauss = stored["python"]
            random.setstate((version, tuple(keys), gauss))
            n = stored["numpy"]
            np.random.set_state((n["kind"], np.array(n["keys"], dtype=np.uint32), n["pos"], n["has_gauss"],
                                 n["cached_gaussian"]))
            torch.set_rng_state(self._tensors["rng/torch"].clone())
            if stored["cuda"] and torch.cuda.is_available() and torch.cuda.device_count() == len(stored["cuda"]):
                torch.cuda.set_rng_state_all([self._tensors[f"rng/cuda/{i}"] for i in stored["cuda"]])
        for gname, generator in generators.items():
            saved = stored["generators"].get(gname)
            if saved is None:
                raise UsageError(f"{self.path}: holds no state of generator {gname!r}")
            if saved["kind"] == "torch" and isinstance(generator, torch.Generator):
                generator.set_state(self._tensors[f"rng/generator/{gname}"].clone())
            elif saved["kind"] == "numpy" and isinstance(generator, np.random.Generator):
                generator.bit_generator.state = saved["state"]
            else:
                raise UsageError(f"{self.path}: generator {gname!r} was a {saved['kind']} generator, "
                                 f"not a {type(generator).__name__}")


def _read(path: Path) -> tuple[dict[str, str] | None, dict[str, torch.Tensor]]:
    try:
        with safe_open(str(path), framework="pt") as handle:
            names = handle.keys()  # a safe_open handle is not a mapping: it cannot be iterated itself
            return handle.metadata(), {key: handle.get_tensor(key) for key in names}
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: a folder, not a checkpoint file") from None
    except (SafetensorError, OSError, ValueError, RuntimeError) as error:
        raise InputError(f"{path}: not a COUCH checkpoint: not a readable safetensors file ({error})") from None


def _layout_refusal(path: Path, version, fingerprint) -> InputError:
    builds = ", ".join(f"{v} (fingerprint {fp[:12]})" for v, fp in FINGERPRINTS.items())
    made = f"{version} (fingerprint {str(fingerprint)[:12]})"
    return InputError(f"{path}: made with feature layout {made}; this code builds {builds}: rebuild the "
                      "features (`cli.py dataset build`) and retrain the model with this code")


def _parse_metadata(path: Path, header: dict[str, str] | None) -> dict:
    text = (header or {}).get(METADATA_KEY)
    if text is None:
        raise InputError(f"{path}: not a COUCH checkpoint (a safetensors file without COUCH metadata)")
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as error:
        raise InputError(f"{path}: not a COUCH checkpoint: its metadata is not JSON ({error})") from None
    tag = meta.get("format") if isinstance(meta, dict) else None
    if tag != FORMAT:
        raise InputError(f"{path}: not a COUCH checkpoint (format {tag!r}; this code reads {FORMAT})")
    need = ("networks", "config", "layout_version", "layout_fingerprint", "dtype", "provenance", "training",
            "optimisers", "schedulers", "rng", "runs")
    lacks = [k for k in need if k not in meta]
    if lacks:
        raise InputError(f"{path}: its checkpoint metadata lacks {', '.join(lacks)}")
    return meta


def load_checkpoint(path: str | Path, *, networks: tuple[str, ...] | list[str] | None = None) -> Checkpoint:
    """Read a checkpoint written by ``save_checkpoint``: the networks it holds (or only ``networks``
    of them) built from its config, with their state loaded strictly and cast to float32.
    Nothing is unpickled; InputError naming the file for anything that is not such a checkpoint."""
    path = Path(path)
    header, tensors = _read(path)
    meta = _parse_metadata(path, header)
    version, fingerprint = meta["layout_version"], meta["layout_fingerprint"]
    try:
        layouts = layouts_for(version, fingerprint)
    except UsageError:
        raise _layout_refusal(path, version, fingerprint) from None
    try:
        config = CouchConfig.from_dict(meta["config"], where=f"{path} config")
    except (UsageError, TypeError) as error:
        raise InputError(f"{path}: its config does not parse: {error}") from None
    if config.layouts().version != layouts.version:
        raise InputError(f"{path}: its config's phases {config.phases!r} do not match its layout {version}")
    if meta["dtype"] not in DTYPES:
        raise InputError(f"{path}: unknown storage dtype {meta['dtype']!r}")
    try:
        training = TrainingState.from_dict(meta["training"], f"{path} training") if meta["training"] else None
        provenance = (DatasetProvenance.from_dict(meta["provenance"], f"{path} provenance")
                      if meta["provenance"] else None)
        if not isinstance(meta["runs"], dict):
            raise UsageError(f"runs must be a JSON object, not {meta['runs']!r}")
        runs = {name: NetworkRun.from_dict(run, f"{path} run of {name}") for name, run in meta["runs"].items()}
    except (UsageError, TypeError) as error:
        raise InputError(f"{path}: its training state, provenance or runs do not parse: {error}") from None

    present = meta["networks"]
    if not isinstance(present, list) or not present or any(n not in NETWORK_CLASSES for n in present):
        raise InputError(f"{path}: its networks {present!r} are not among {', '.join(NETWORK_CLASSES)}")
    wanted = list(present) if networks is None else list(networks)
    absent = [n for n in wanted if n not in present]
    if absent:
        raise UsageError(f"{path} holds {', '.join(present)}, not {', '.join(absent)}")

    expected = _expected_names(path, meta, present)
    missing, extra = sorted(expected - set(tensors)), sorted(set(tensors) - expected)
    if missing or extra:
        raise InputError(f"{path}: tensors missing {_few(missing)}, unexpected {_few(extra)}")

    built = {}
    for name in wanted:
        with torch.random.fork_rng(devices=[]):  # the initial weights are overwritten: leave the RNG as it was
            module = NETWORK_CLASSES[name](getattr(config, name), layouts)
        own = module.state_dict()
        state = {}
        for key, target in own.items():
            t = tensors[f"{name}/{key}"]
            if tuple(t.shape) != tuple(target.shape):
                raise InputError(f"{path}: tensor {name}/{key} has shape {tuple(t.shape)}, the config builds "
                                 f"{tuple(target.shape)}")
            if t.dtype not in (target.dtype, DTYPES[meta["dtype"]]):
                raise InputError(f"{path}: tensor {name}/{key} is {t.dtype}, expected {target.dtype}")
            state[key] = t.to(target.dtype)
        module.load_state_dict(state, strict=True)
        built[name] = module.eval()
    rest = {k: v for k, v in tensors.items() if k.startswith(("optim/", "rng/"))}
    if any(name not in present for name in runs):
        raise InputError(f"{path}: runs recorded for {', '.join(sorted(set(runs) - set(present)))}, "
                         "networks it does not hold")
    return Checkpoint(path, config, built, version, fingerprint, meta["dtype"], training, provenance, meta, runs, rest)


def _expected_names(path: Path, meta: dict, present: list[str]) -> set[str]:
    """Every tensor name the metadata accounts for (the networks' from a module built on the
    config's sizes, the optimisers' and RNGs' from the metadata)."""
    config = CouchConfig.from_dict(meta["config"])
    layouts = config.layouts()
    names = set()
    with torch.device("meta"):  # no memory and no random initialisation: only the keys are wanted
        for name in present:
            names |= {f"{name}/{k}" for k in NETWORK_CLASSES[name](getattr(config, name), layouts).state_dict()}
    try:
        for name, stored in meta["optimisers"].items():
            if name not in present:
                raise InputError(f"{path}: optimiser state for {name!r}, a network it does not hold")
            for index, entry in stored["state"].items():
                names |= {f"optim/{name}/{index}/{key}" for key in entry["tensors"]}
        if meta["rng"] is not None:
            names.add("rng/torch")
            names |= {f"rng/cuda/{i}" for i in meta["rng"]["cuda"]}
            names |= {f"rng/generator/{g}" for g, s in meta["rng"]["generators"].items() if s["kind"] == "torch"}
    except (KeyError, TypeError, AttributeError) as error:
        raise InputError(f"{path}: its optimiser or RNG metadata is malformed ({error!r})") from None
    return names


def _few(names: list[str]) -> str:
    if not names:
        return "none"
    return ", ".join(names[:5]) + (f" and {len(names) - 5} more" if len(names) > 5 else "")


# ---- assembling one file from several runs ---------------------------------------------------------
def network_run(ckpt: Checkpoint, name: str) -> NetworkRun:
    """The run that trained network ``name`` of a loaded checkpoint: a packed file's record of it, or
    a run's own checkpoint (from `cli.py train`) with its training state, data and file's sha256."""
    if name in ckpt.runs:
        return ckpt.runs[name]
    if ckpt.training is not None and ckpt.metadata["networks"] == [name]:
        return NetworkRun(ckpt.training, ckpt.provenance, file_sha256(ckpt.path))
    raise InputError(f"{ckpt.path}: holds no training run of {name} to record (a run's checkpoint, "
                     "from `cli.py train`, or a packed file)")


def pack_networks(sources: Mapping[str, str | Path], out: str | Path, *, dtype: str = "float16") -> Path:
    """One file holding each network of ``sources`` ({network: checkpoint path}) with its weights
    and normalisation, no optimiser or RNG state, and per network the run it came from
    (``NetworkRun``: the run's final training state and data, its file's sha256); an assembled
    source passes its own run on. The sources must share the feature layout (they run together);
    each network keeps its own config. ``dtype`` as in save_checkpoint (float16: a shipped set)."""
    if not sources:
        raise UsageError("pack_networks needs at least one network's checkpoint")
    unknown = sorted(set(sources) - set(NETWORK_CLASSES))
    if unknown:
        raise UsageError(f"unknown networks {', '.join(unknown)} (known: {', '.join(NETWORK_CLASSES)})")
    loaded: dict[str, Checkpoint] = {}
    modules: dict[str, nn.Module] = {}
    runs: dict[str, NetworkRun] = {}
    for name, source in sources.items():
        source = Path(source)
        ckpt = load_checkpoint(source, networks=[name])
        runs[name] = network_run(ckpt, name)
        loaded[name], modules[name] = ckpt, ckpt.networks[name]
    first = next(iter(loaded.values()))
    for name, ckpt in loaded.items():
        if (ckpt.layout_version, ckpt.layout_fingerprint) != (first.layout_version, first.layout_fingerprint):
            raise InputError(f"{ckpt.path} ({name}) is laid out as {ckpt.layout_version}, {first.path} as "
                             f"{first.layout_version}: networks that run together must share the feature layout")
    parts = {name: getattr(loaded[name].config if name in loaded else first.config, name) for name in NETWORK_CLASSES}
    config = CouchConfig(**parts, phases=first.config.phases)
    return save_checkpoint(out, modules, config=config, dtype=dtype, runs=runs)

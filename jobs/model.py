"""`model info [CKPT]`: what a COUCH checkpoint holds, as JSON; `model pack`: one file from the
networks of several training runs (the shipped set is made so).

Why: a checkpoint's sizes, layout version and training data decide whether it can run on a
dataset's features; printing them from the file itself (synth.checkpoint) answers that without
reading code. Without CKPT the shipped model, SHIPPED_MODEL, is described; it does not exist until
the networks are trained, and the job says so (exit 2).

Per network: its layers (name, kind, in and out sizes, activation, dropout, parameters, experts),
its parameter count and config, and the sizes that characterise it: ContactNet's latent size,
ControlNet's LSTM layers and hidden size, PoseNet's experts. For the file: the format, storage
dtype, feature layout version and fingerprint, the training data (provenance), epochs and time;
for an assembled file the same per network, from the run each network came from.

`model pack --contactnet A --controlnet B --posenet C --out OUT [--dtype float16|float32]`
(synth.checkpoint.pack_networks): the weights and normalisation of each, no optimiser state, each
network's run recorded; float16 by default (the shipped model: half the size, the statistics kept
in float32).
"""
from __future__ import annotations

import json
from pathlib import Path

from core.errors import InputError, UsageError
from synth.checkpoint import FORMAT, Checkpoint, NetworkRun, TrainingState, load_checkpoint, pack_networks
from synth.networks import describe

SHIPPED_MODEL = Path(__file__).resolve().parent.parent / "data" / "models" / "couch-default.safetensors"


def _network_info(name: str, module) -> dict:
    info = describe(module)
    config = info["config"]
    if name == "contactnet":
        info["latent_size"] = config["latent_size"]
    elif name == "controlnet":
        info["lstm"] = {"layers": config["lstm_layers"], "hidden_size": config["lstm_hidden"]}
    else:
        info["experts"] = config["experts"]
    return info


def _state_info(t: TrainingState | None) -> dict | None:
    if t is None:
        return None
    return {"epoch": t.epoch, "epochs": t.epochs, "seed": t.seed, "elapsed_s": t.elapsed_s,
            "last_losses": dict(t.loss_history[-1]) if t.loss_history else None,
            "teacher_forcing": t.teacher_forcing, "settings": dict(t.settings) if t.settings is not None else None,
            "initialised_from": _run_info(t.initialised_from) if t.initialised_from is not None else None}


def _run_info(run: NetworkRun) -> dict:
    """A network's run: its training state (with the run a fine-tune started from), file and data."""
    return {**_state_info(run.training), "checkpoint_sha256": run.checkpoint_sha256,
            "data": run.provenance.to_dict() if run.provenance is not None else None}


def _training_info(ckpt: Checkpoint) -> dict | None:
    return _state_info(ckpt.training)


def model_info(path: Path) -> dict:
    """The JSON-ready summary of the checkpoint at ``path``."""
    ckpt = load_checkpoint(path)
    networks = {name: _network_info(name, module) for name, module in ckpt.networks.items()}
    for name, run in ckpt.runs.items():
        networks[name]["training"] = _run_info(run)
    return {
        "checkpoint": str(path), "format": FORMAT, "dtype": ckpt.dtype, "phases": ckpt.config.phases,
        "layout_version": ckpt.layout_version, "layout_fingerprint": ckpt.layout_fingerprint,
        "parameters": sum(n["parameters"] for n in networks.values()),
        "networks": networks,
        "training_data": ckpt.provenance.to_dict() if ckpt.provenance is not None else None,
        "training": _training_info(ckpt),
        "resumable": bool(ckpt.metadata["optimisers"]) and ckpt.metadata["rng"] is not None,
    }


def run(args) -> int:
    if args.model_command == "pack":
        sources = {name: getattr(args, name) for name in ("contactnet", "controlnet", "posenet")
                   if getattr(args, name) is not None}
        if not sources:
            raise UsageError("model pack needs at least one of --contactnet, --controlnet, --posenet")
        out = pack_networks(sources, args.out, dtype=args.dtype)
        print(json.dumps({"out": str(out), "bytes": out.stat().st_size, "dtype": args.dtype,
                          "networks": list(sources)}))
        return 0
    path = args.ckpt
    if path is None:
        if not SHIPPED_MODEL.exists():
            raise InputError(f"there is no shipped model yet: {SHIPPED_MODEL} does not exist (it is written once "
                             "the networks are trained); pass a checkpoint: cli.py model info CKPT")
        path = SHIPPED_MODEL
    print(json.dumps(model_info(path), indent=2))
    return 0

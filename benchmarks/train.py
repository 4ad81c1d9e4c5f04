"""Training and inference speed of the COUCH networks at the paper's sizes (or ``--preset compact``);
prints one JSON object.

Training: per network, samples per second of synth.training.train_step (the job's own step: the
batch normalised by the module's statistics, forward, loss, backward, Adam) on synthetic features
of the layouts' sizes (standard normal values: speed does not depend on them), batch 32 (the
TrainSettings default), torch threads = the machine's cores, after ``--warmup`` steps; a sample is a
PoseNet or ContactNet pair, or a 60-frame ControlNet window (its frames/s beside it), the ControlNet
rolled out frame by frame with scheduled sampling at teacher forcing 0.5. ``projected_150_epochs_h``
scales that to the COUCH dataset's 3 hours at 30 fps (324,000 pairs, 5,400 windows) over the
paper's 150 epochs (ContactNet: no projection, its pair count depends on the seated segments).
Inference (issue 12's target): PoseNet frames per second at batch 1 on one CPU thread
(torch.set_num_threads(1), inference mode, eval: the input normalised, the network, the output
denormalised), target >= 500; beside it batch 8 (eight sequences synthesised at once: frames of
all of them per second), where the experts' weights read per step serve eight frames. With CUDA present, the same on the GPU. Usage: python
benchmarks/train.py [--steps 100] [--controlnet-steps 10] [--frames 2000] [--threads N] [--preset paper|compact]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch

from synth.checkpoint import NETWORK_CLASSES
from synth.networks import CouchConfig, parameter_count
from synth.training import Batches, Samples, TrainSettings, train_step

DATASET_PAIRS = 3 * 3600 * 30  # COUCH: 3 hours at the models' 30 fps
EPOCHS = 150
INFERENCE_TARGET_FPS = 500.0


def synthetic_samples(network: str, config: CouchConfig, count: int, generator: torch.Generator) -> Samples:
    """``count`` samples of the network's feature sizes (raw values, standard normal)."""
    layouts = config.layouts()
    if network == "posenet":
        sizes = {"x": (layouts.posenet_input.total,), "gating": (layouts.gating_input.total,),
                 "y": (layouts.posenet_output.total,)}
    elif network == "controlnet":
        frames = config.controlnet.sequence_frames
        sizes = {"x": (frames, layouts.controlnet_input.total), "y": (frames, layouts.controlnet_output.total)}
    else:
        sizes = {"x": (layouts.contactnet_input.total,), "y": (layouts.contactnet_output.total,)}
    tensors = {k: torch.randn((count, *s), generator=generator) for k, s in sizes.items()}
    if network == "contactnet":
        tensors["mask"] = torch.ones(count, layouts.contactnet_output.total)
    return Samples(tensors)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def training_speed(network: str, config: CouchConfig, device: torch.device, steps: int, warmup: int) -> dict:
    settings = TrainSettings.paper(network)
    torch.manual_seed(0)
    model = NETWORK_CLASSES[network](getattr(config, network), config.layouts()).to(device)
    optimiser = torch.optim.Adam(model.parameters(), lr=settings.lr)
    generator = torch.Generator().manual_seed(1)
    samples = synthetic_samples(network, config, settings.batch_size * min(steps + warmup, 8), generator).to(device)
    batches = list(Batches(samples, settings.batch_size, generator))
    sampling = torch.Generator(device=device).manual_seed(2)
    for i in range(warmup):
        train_step(model, batches[i % len(batches)], optimiser, teacher_forcing=0.5, generator=sampling)
    _sync(device)
    start = time.perf_counter()
    for i in range(steps):
        train_step(model, batches[i % len(batches)], optimiser, teacher_forcing=0.5, generator=sampling)
    _sync(device)
    seconds = time.perf_counter() - start
    per_s = steps * settings.batch_size / seconds
    out = {"parameters": parameter_count(model), "batch_size": settings.batch_size, "steps": steps,
           "seconds": round(seconds, 3), "samples_per_s": round(per_s, 2)}
    if network == "controlnet":
        frames = config.controlnet.sequence_frames
        out["frames_per_s"] = round(per_s * frames, 1)
        out["projected_150_epochs_h"] = round(DATASET_PAIRS / frames / per_s * EPOCHS / 3600, 2)
    elif network == "posenet":
        out["projected_150_epochs_h"] = round(DATASET_PAIRS / per_s * EPOCHS / 3600, 2)
    return out


@torch.inference_mode()
def posenet_inference(config: CouchConfig, device: torch.device, frames: int, batch: int = 1) -> dict:
    """Frames per second of PoseNet steps at ``batch`` (1: one sequence; more: that many sequences
    synthesised at once, each step giving ``batch`` frames): normalise, predict, denormalise."""
    torch.manual_seed(0)
    layouts = config.layouts()
    model = NETWORK_CLASSES["posenet"](config.posenet, layouts).to(device).eval()
    generator = torch.Generator().manual_seed(3)
    x = torch.randn(64, batch, layouts.posenet_input.total, generator=generator).to(device)
    g = torch.randn(64, batch, layouts.gating_input.total, generator=generator).to(device)

    def frame(i: int) -> torch.Tensor:
        out = model(model.normalise_input(x[i % 64]), model.normalise_gating(g[i % 64]))
        return model.denormalise_output(out.prediction)

    for i in range(50):
        frame(i)
    _sync(device)
    times = []
    start = time.perf_counter()
    for i in range(frames):
        t0 = time.perf_counter()
        frame(i)
        _sync(device)
        times.append(time.perf_counter() - t0)
    seconds = time.perf_counter() - start
    times.sort()
    fps = frames * batch / seconds
    return {"batch": batch, "frames": frames * batch, "frames_per_s": round(fps, 1), "p50_ms": round(times[len(times) // 2] * 1e3, 3),
            "p99_ms": round(times[int(len(times) * 0.99)] * 1e3, 3), "target_fps": INFERENCE_TARGET_FPS,
            "meets_target": fps >= INFERENCE_TARGET_FPS}


def shipped_model_load() -> dict:
    """Seconds to load the shipped model (jobs.model.SHIPPED_MODEL) with all three networks built,
    median of three loads (issue 12: under 2 s)."""
    from jobs.model import SHIPPED_MODEL
    from synth.checkpoint import load_checkpoint

    if not SHIPPED_MODEL.exists():
        return {"path": str(SHIPPED_MODEL), "exists": False}
    times = []
    for _ in range(3):
        start = time.perf_counter()
        load_checkpoint(SHIPPED_MODEL)
        times.append(time.perf_counter() - start)
    return {"path": str(SHIPPED_MODEL), "exists": True, "bytes": SHIPPED_MODEL.stat().st_size,
            "load_s_median": round(sorted(times)[1], 3), "target_s": 2.0, "meets_target": sorted(times)[1] < 2.0}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100, help="timed training steps (PoseNet, ContactNet)")
    parser.add_argument("--controlnet-steps", type=int, default=10,
                        help="timed ControlNet steps (each rolls 32 windows of 60 frames out frame by frame)")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--frames", type=int, default=2000, help="PoseNet inference frames timed")
    parser.add_argument("--no-cuda", action="store_true", help="CPU only, even where CUDA is present")
    parser.add_argument("--threads", type=int, help="torch threads for training (default: the machine's cores)")
    parser.add_argument("--preset", choices=("paper", "compact"), default="paper",
                        help="the network sizes (compact: synth.networks CouchConfig.compact, the shipped model's)")
    args = parser.parse_args()

    config = CouchConfig.compact() if args.preset == "compact" else CouchConfig.paper()
    steps = {"contactnet": args.steps, "controlnet": args.controlnet_steps, "posenet": args.steps}
    devices = [torch.device("cpu")]
    if torch.cuda.is_available() and not args.no_cuda:
        devices.append(torch.device("cuda"))
    cores = os.cpu_count() or 1
    threads = args.threads or cores
    result: dict = {"benchmark": "train", "config": args.preset, "phases": config.phases}
    for device in devices:
        torch.set_num_threads(threads)
        training = {name: training_speed(name, config, device, steps[name], args.warmup) for name in NETWORK_CLASSES}
        if device.type == "cpu":
            torch.set_num_threads(1)
        result[device.type] = {"torch_threads": threads,
                               "training": training,
                               "posenet_inference_batch1" + ("_1_thread" if device.type == "cpu" else ""):
                                   posenet_inference(config, device, args.frames),
                               "posenet_inference_batch8" + ("_1_thread" if device.type == "cpu" else ""):
                                   posenet_inference(config, device, max(args.frames // 8, 10), batch=8)}
    torch.set_num_threads(threads)
    result["shipped_model"] = shipped_model_load()
    result["meets_target"] = result["cpu"]["posenet_inference_batch1_1_thread"]["meets_target"]
    result.update(cpus=cores, machine=platform.machine(), processor=platform.processor() or None,
                  python=platform.python_version(), torch=torch.__version__,
                  cuda_device=torch.cuda.get_device_name(0) if "cuda" in result else None)
    print(json.dumps(result))


if __name__ == "__main__":
    main()

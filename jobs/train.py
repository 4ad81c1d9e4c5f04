"""`train contactnet|controlnet|posenet --data DIR --out CKPT`: train one COUCH network on a built
features folder (`cli.py dataset build`), as synth.training does it.

Why a job: the epoch loop, datasets and checkpoints are synth.training's; this module adds what a
person watching a run needs: a progress bar on stderr (tqdm: epoch, losses, ETA), after every epoch
the JSON log beside the checkpoint (CKPT's name with ``.log.json``: per epoch the train and
validation losses, lr, teacher-forcing probability and seconds), at the end the loss curve
(``.loss.png``) and a JSON summary on stdout (epochs, final losses, seconds, samples/s, paths).

``--small`` trains synth.training.small_config (every layer a few units wide: a smoke run in
seconds, not a model); ``--preset published-code`` the published code's sizes and its ramp phases;
``--preset compact`` the paper's structure sized for a CPU (synth.networks CouchConfig.compact:
ControlNet's LSTM of 256, a smaller PoseNet); ``--lr`` replaces the paper's initial learning rate (the cosine decay still
ends at the paper's final rate);
``--phases`` overrides the preset's (it must match the features'). ``--resume CKPT`` continues the
run that wrote CKPT with its own config, settings and seed (so those options are refused with it);
``--init CKPT`` starts a new run (its own epochs, rate and seed) from the weights of CKPT's network,
at CKPT's sizes (synth.training.train_network's ``init``: a fine-tune);
``--stop-after N`` ends this call after N epochs, leaving a resumable checkpoint.
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

from core.errors import UsageError
from core.files import atomic_output
from synth.networks import CouchConfig
from synth.training import TrainingRun, TrainSettings, small_config, train_network


PRESETS = {"paper": CouchConfig.paper, "published-code": CouchConfig.published_code, "compact": CouchConfig.compact}


def log_path(ckpt: Path) -> Path:
    return ckpt.with_name(ckpt.stem + ".log.json")


def plot_path(ckpt: Path) -> Path:
    return ckpt.with_name(ckpt.stem + ".loss.png")


def _config(args) -> CouchConfig | None:
    if args.resume is not None:
        given = [f"--{n.replace('_', '-')}" for n in ("epochs", "small", "preset", "phases", "seed", "lr", "init")
                 if getattr(args, n) not in (None, False)]
        if given:
            raise UsageError(f"--resume continues the run with its own config and settings: drop {', '.join(given)}")
        return None
    if args.init is not None and not args.preset:
        if args.small or args.phases:
            raise UsageError("--init trains at CKPT's sizes and phases: drop --small and --phases, or give the "
                             "--preset they must match")
        return None  # the checkpoint's sizes
    config = PRESETS[args.preset or "paper"]()
    if args.small:
        config = small_config(config.phases)
    return replace(config, phases=args.phases) if args.phases else config


def epoch_log(run_info: dict, history) -> dict:
    """The JSON log: the run's description and one entry per epoch done."""
    return {**run_info, "epochs": [{"epoch": i + 1, **record} for i, record in enumerate(history)]}


def write_log(path: Path, data: dict) -> None:
    with atomic_output(path) as handle:
        json.dump(data, handle, indent=2)
        handle.write("\n")


def write_loss_plot(path: Path, history, title: str) -> None:
    """Train and validation loss per epoch (log scale where positive) and, below, the learning rate
    and the teacher-forcing probability."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = list(range(1, len(history) + 1))
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 6), sharex=True, gridspec_kw={"height_ratios": (2, 1)})
    for key, style in (("train_loss", "-o"), ("val_loss", "-s")):
        values = [r.get(key, float("nan")) for r in history]
        top.plot(epochs, values, style, ms=3, label=key.replace("_", " "))
    if all(r.get(k, 1.0) > 0 for r in history for k in ("train_loss", "val_loss")):
        top.set_yscale("log")
    top.set_ylabel("loss (normalised features)")
    top.set_title(title, fontsize=10)
    top.legend(fontsize=8)
    bottom.plot(epochs, [r["lr"] for r in history], "-", color="C2", label="learning rate")
    bottom.set_ylabel("learning rate")
    bottom.set_xlabel("epoch")
    if any("teacher_forcing" in r for r in history):
        twin = bottom.twinx()
        twin.plot(epochs, [r.get("teacher_forcing", float("nan")) for r in history], "--", color="C3")
        twin.set_ylabel("teacher forcing", color="C3")
        twin.set_ylim(-0.05, 1.05)
    fig.tight_layout()
    with atomic_output(path, "wb") as handle:
        fig.savefig(handle, format="png", dpi=90)
    plt.close(fig)


class _Progress:
    """A tqdm bar over the batches of this call's epochs, on stderr, with the latest losses. Where
    stderr is not a terminal (a run under nohup, a batch queue) tqdm draws nothing: then one plain
    line every ``line_every_s`` seconds says the epoch, batches done, rate, loss and ETA instead."""

    def __init__(self, network: str, line_every_s: float = 60.0, clock=time.monotonic, stream=None) -> None:
        self.network, self.bar, self.postfix, self.last = network, None, {}, 0
        self.line_every_s, self.clock, self.stream = line_every_s, clock, stream
        self.done = self.total = 0
        self.started = self.last_line = 0.0
        self.loss = float("nan")

    def start(self, first: int, last: int, batches: int) -> None:
        from tqdm import tqdm

        self.last = last
        self.stream = self.stream if self.stream is not None else sys.stderr
        self.total = (last - first) * batches
        self.bar = tqdm(total=self.total, desc=self.network, unit="batch", file=self.stream,
                        dynamic_ncols=True, disable=None)
        self.postfix = {"epoch": f"{first + 1}/{last}"}
        self.started = self.last_line = self.clock()

    def step(self, losses: dict[str, float]) -> None:
        self.done += 1
        self.loss = losses["loss"]
        self.postfix["loss"] = f"{losses['loss']:.4g}"
        self.bar.set_postfix(self.postfix, refresh=False)
        self.bar.update(1)
        if self.bar.disable and self.clock() - self.last_line >= self.line_every_s:
            self.line()

    def line(self) -> None:
        """One progress line (the bar's content) for a stream that is not a terminal."""
        now = self.clock()
        self.last_line = now
        rate = self.done / (now - self.started) if now > self.started else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        print(f"{self.network}: epoch {self.postfix['epoch']}, batch {self.done:,} of {self.total:,}, "
              f"{rate:.2f} batches/s, loss {self.loss:.4g}, ETA {eta / 60:.1f} min", file=self.stream, flush=True)

    def epoch(self, epoch: int, record: dict, last: int) -> None:
        self.postfix["epoch"] = f"{min(epoch + 2, last)}/{last}"
        if "val_loss" in record:
            self.postfix["val"] = f"{record['val_loss']:.4g}"
        self.bar.set_postfix(self.postfix)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def summary(run: TrainingRun, log: Path, plot: Path) -> dict:
    last = run.history[-1] if run.history else {}
    return {"network": run.network, "checkpoint": str(run.checkpoint), "log": str(log), "plot": str(plot),
            "epochs": len(run.history), "epochs_planned": run.settings.epochs, "epochs_this_run": run.epochs_run,
            "finished": run.finished, "final_train_loss": last.get("train_loss"),
            "final_val_loss": last.get("val_loss"), "seconds": round(run.seconds, 3),
            "samples_per_s": round(run.samples_per_s, 1), "train_samples": run.train_samples,
            "test_samples": run.test_samples, "device": run.device, "seed": run.seed}


def run(args) -> int:
    config = _config(args)
    if args.threads is not None:
        if args.threads < 1:
            raise UsageError(f"--threads must be at least 1, not {args.threads}")
        torch.set_num_threads(args.threads)
    settings = None
    if args.resume is None:
        settings = TrainSettings.paper(args.network)
        if args.epochs is not None:
            settings = replace(settings, epochs=args.epochs)
        if args.lr is not None:
            floor = settings.final_lr or 0.0
            if not args.lr > floor:
                raise UsageError(f"--lr must be a rate above {floor:g} (the cosine decay's final rate, or 0 without "
                                 f"one), not {args.lr:g}")
            settings = replace(settings, lr=args.lr)
    out = Path(args.out)
    log, plot = log_path(out), plot_path(out)
    progress = _Progress(args.network)
    info = {"network": args.network, "checkpoint": str(out), "data": str(args.data), "resumed_from":
            str(args.resume) if args.resume is not None else None,
            "initialised_from": str(args.init) if args.init is not None else None}

    def on_epoch(epoch: int, history, run_settings: TrainSettings) -> None:
        progress.epoch(epoch, history[-1], progress.last)
        write_log(log, epoch_log({**info, "settings": run_settings.to_dict(), "finished": False}, history))

    try:
        result = train_network(args.data, out, args.network, config=config, settings=settings, resume=args.resume,
                               init=args.init,
                               seed=args.seed if args.seed is not None else 0, device=args.device,
                               stop_after=args.stop_after, on_step=progress.step, on_epoch=on_epoch,
                               on_start=progress.start)
    finally:
        progress.close()
    start = result.initialised_from  # a resumed fine-tune has no --init: its start comes from the run
    info["initialised_from_sha256"] = start.checkpoint_sha256 if start is not None else None
    info.update(device=result.device, seed=result.seed, settings=result.settings.to_dict(),
                phases=result.config.phases, config=getattr(result.config, result.network).to_dict(),
                finished=result.finished)
    write_log(log, epoch_log(info, result.history))
    write_loss_plot(plot, result.history, f"{result.network}: {len(result.history)} of {result.settings.epochs} "
                                          f"epochs, batch {result.settings.batch_size}")
    print(json.dumps(summary(result, log, plot)))
    return 0

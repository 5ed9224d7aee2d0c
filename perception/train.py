"""Trains the suction U-net (Shao & Hu, eq. 2) on a dataset directory.

    python -m perception.train --data DIR [DIR ...] --mode rgb|rgbd|rgbpoints|rgbpoints_curvature
        --out FILE
        [--epochs N --batch-size B --width W --seed S --workers 0 --resume]
        [--precision auto|float32|bfloat16] [--points metric|box]

Several dataset directories train as one (their train and val splits pooled).

Loss: eq. 2's weighted cross-entropy, alpha y (-log p) - (1 - y) log(1 - p),
computed on the logits (``binary_cross_entropy_with_logits`` with
``pos_weight`` = alpha) for numerical stability; alpha defaults to the
paper's 5 / 4 / 2 for rgb / rgbd / rgbpoints. Eq. 2's beta w^2 term is Adam's
(coupled L2) ``weight_decay`` = 1e-4. The paper gives "learning rate 0.001
with a decay 0.8" and no optimiser; we use Adam at lr 1e-3 decayed by 0.8
per epoch (ExponentialLR). Augmentation: random horizontal / vertical flips
and 90-degree rotations, the same for input and target; and, on the colour
channels only, a random brightness, contrast, white balance, sometimes grey,
and pixel noise, so the network leans on geometry where colour misleads.
Before the first epoch the network's input standardisation is set to the
train split's per-channel mean and standard deviation
(:class:`perception.unet.SuctionUNet`; ``--no-input-statistics`` leaves it
off).
``--points`` picks the depth and point scaling (:mod:`perception.encoding`;
"metric", the default, does not tie the network to one box size) and is
recorded in the weights' meta, which the detector and evaluation read.

All train and val scenes are encoded once, up front, and held in memory
(about 0.4 MB per scene for rgbpoints); ``--workers`` processes encode them.
Randomness (init, shuffling, augmentation) comes from ``--seed`` through
torch only, so a run is reproducible and a resumed run continues exactly.

Precision: ``--precision bfloat16`` runs the forward and backward passes
under ``torch.autocast("cpu", dtype=torch.bfloat16)`` (the AVX-512 BF16 / AMX
units) with float32 master weights, optimiser state and loss; ``auto`` (the
default) picks it where the CPU supports bf16 (`perception.inference`), else
float32. Weights and activations are channels-last either way. Validation
loss is always computed in float32, so runs at either precision compare.

Every epoch writes FILE.ckpt (model, optimiser, scheduler, epoch, RNG states,
history); ``--resume`` continues from it. At the end FILE gets the weights
(``torch.save`` dict: state_dict, mode, in_channels, width, meta), written
atomically, and FILE.log.json the training log.
"""

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from perception.encoding import (
    MODES,
    POINT_ENCODINGS,
    PerceptionError,
    encode_scene,
    load_scene,
    split_entries,
)
from perception.errors import cli_entry
from perception.inference import PRECISIONS, resolve_precision
from perception.unet import SuctionUNet, atomic_torch_save, count_parameters, save_weights

ALPHA = {"rgb": 5.0, "rgbd": 4.0, "rgbpoints": 2.0, "rgbpoints_curvature": 2.0}
OPTIMISER = "Adam (fused) lr {lr:g}, ExponentialLR gamma {decay:g} per epoch, weight decay {wd:g}"


@dataclass
class TrainConfig:
    """Everything that defines a training run."""

    data: list[str]
    mode: str
    out: str
    epochs: int = 20
    batch_size: int = 8
    width: float = 1.0
    seed: int = 0
    workers: int = 0
    resume: bool = False
    lr: float = 1e-3
    lr_decay: float = 0.8
    weight_decay: float = 1e-4
    alpha: float | None = None
    threads: int = 2
    quiet: bool = False
    precision: str = "auto"
    points: str = "metric"
    color_jitter: bool = True
    input_statistics: bool = True

    def positive_weight(self) -> float:
        return float(ALPHA[self.mode] if self.alpha is None else self.alpha)


def weighted_bce(logits: torch.Tensor, target: torch.Tensor, alpha: float) -> torch.Tensor:
    """Eq. 2 without the weight-decay term, averaged over pixels, from logits."""
    return F.binary_cross_entropy_with_logits(
        logits, target, pos_weight=torch.tensor(alpha, dtype=logits.dtype))


def augment(x: torch.Tensor, y: torch.Tensor,
            generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample random flips and 90-degree rotations, the same for input and target."""
    n = x.shape[0]
    flips = torch.randint(0, 2, (n, 2), generator=generator)
    turns = torch.randint(0, 4, (n,), generator=generator)
    xs, ys = [], []
    for i in range(n):
        xi, yi = x[i], y[i]
        dims = [d for d, f in zip((-1, -2), flips[i].tolist(), strict=True) if f]
        if dims:
            xi, yi = torch.flip(xi, dims), torch.flip(yi, dims)
        k = int(turns[i])
        if k:
            xi, yi = torch.rot90(xi, k, (-2, -1)), torch.rot90(yi, k, (-2, -1))
        xs.append(xi)
        ys.append(yi)
    return torch.stack(xs), torch.stack(ys)


def jitter_colors(x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Random brightness, contrast and white balance, sometimes grey, and pixel noise, on
    the first three (RGB) channels of each sample; the other channels are kept."""
    n = x.shape[0]

    def uniform(lo: float, hi: float, *shape: int) -> torch.Tensor:
        return lo + (hi - lo) * torch.rand(n, *shape, generator=generator)

    rgb = x[:, :3]
    mean = rgb.mean(dim=(1, 2, 3), keepdim=True)
    rgb = (rgb - mean) * uniform(0.7, 1.3, 1, 1, 1) + mean  # contrast
    rgb = rgb * uniform(0.7, 1.3, 1, 1, 1) * uniform(0.88, 1.12, 3, 1, 1)  # light, balance
    grey = (torch.rand(n, generator=generator) < 0.1).view(n, 1, 1, 1)
    rgb = torch.where(grey, rgb.mean(dim=1, keepdim=True).expand_as(rgb), rgb)
    rgb = rgb + torch.randn(rgb.shape, generator=generator) * uniform(0.0, 0.03, 1, 1, 1)
    return torch.cat([rgb.clamp(0.0, 1.0), x[:, 3:]], dim=1)


def _encode_entry(args: tuple[str, dict, str, str]) -> tuple[np.ndarray, np.ndarray]:
    data_dir, entry, mode, points = args
    x, target, _ = encode_scene(load_scene(data_dir, entry), mode, points=points)
    return x, target


def load_split(data_dir: str | Path | list, split: str, mode: str, *, workers: int = 0,
               points: str = "metric") -> tuple[torch.Tensor, torch.Tensor]:
    """Encoded inputs (N, C, 128, 128) and float targets (N, 1, 64, 64) of one split
    (of several datasets, pooled, when given a list of directories)."""
    dirs = [data_dir] if isinstance(data_dir, str | Path) else list(data_dir)
    jobs = [(str(d), entry, mode, points) for d in dirs for entry in split_entries(d, split)]
    if workers > 0 and len(jobs) > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            pairs = list(pool.map(_encode_entry, jobs, chunksize=4))
    else:
        pairs = [_encode_entry(job) for job in jobs]
    if not pairs:
        channels = MODES[mode]
        return torch.zeros(0, channels, 128, 128), torch.zeros(0, 1, 64, 64)
    x = torch.from_numpy(np.stack([p[0] for p in pairs]))
    y = torch.from_numpy(np.stack([p[1] for p in pairs]).astype(np.float32))[:, None]
    return x, y


def input_statistics(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-channel mean and standard deviation (C,) of inputs (N, C, H, W), over every
    pixel; a std under 1e-3 (a channel that hardly varies) is taken as 1e-3."""
    flat = x.transpose(0, 1).reshape(x.shape[1], -1).double()
    return flat.mean(dim=1).float(), flat.std(dim=1).clamp(min=1e-3).float()


class _Progress:
    """A one-line progress bar on stderr."""

    def __init__(self, *, total: int, label: str, enabled: bool):
        self.total, self.label, self.enabled = total, label, enabled

    def update(self, done: int, loss: float) -> None:
        if not self.enabled:
            return
        filled = int(20 * done / max(self.total, 1))
        sys.stderr.write(f"\r{self.label} [{'#' * filled}{'.' * (20 - filled)}] "
                         f"{done}/{self.total} loss {loss:.4f}")
        sys.stderr.flush()

    def finish(self, text: str) -> None:
        if self.enabled:
            sys.stderr.write(f"\r{self.label} {text}\033[K\n")
            sys.stderr.flush()


def _channels_last(x: torch.Tensor) -> torch.Tensor:
    return x.contiguous(memory_format=torch.channels_last)


def _evaluate_loss(model: SuctionUNet, x: torch.Tensor, y: torch.Tensor, *, alpha: float,
                   batch_size: int) -> float | None:
    """Mean loss over (x, y) in float32 (whatever precision trains)."""
    if len(x) == 0:
        return None
    model.eval()
    total = 0.0
    with torch.no_grad():
        for start in range(0, len(x), batch_size):
            xb, yb = x[start:start + batch_size], y[start:start + batch_size]
            total += float(weighted_bce(model.logits(_channels_last(xb)), yb, alpha)) * len(xb)
    return total / len(x)


_RESUME_KEYS = ("mode", "width", "batch_size", "seed", "lr", "lr_decay", "weight_decay",
                "points", "color_jitter", "input_statistics")


def train(config: TrainConfig) -> dict:
    """Runs (or resumes) training; returns the log that is also written beside the weights."""
    if config.mode not in MODES:
        raise PerceptionError(f"expected a mode in {sorted(MODES)}, got {config.mode!r}",
                              key="--mode")
    if config.epochs < 1 or config.batch_size < 1 or not config.width > 0:
        raise PerceptionError("expected --epochs >= 1, --batch-size >= 1 and --width > 0")
    if config.points not in POINT_ENCODINGS:
        raise PerceptionError(f"expected one of {list(POINT_ENCODINGS)}, got "
                              f"{config.points!r}", key="--points")
    if isinstance(config.data, str | Path):
        config.data = [str(config.data)]
    try:
        precision = resolve_precision(config.precision)
    except ValueError as error:
        raise PerceptionError(str(error), key="--precision") from None
    if config.threads > 0:
        torch.set_num_threads(config.threads)
    out = Path(config.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    ckpt_path = out.with_name(out.name + ".ckpt")
    log_path = out.with_name(out.name + ".log.json")
    alpha = config.positive_weight()

    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    model = SuctionUNet(MODES[config.mode], config.width).to(
        memory_format=torch.channels_last)
    # fused: one kernel for Adam's update (at width 1.0 the per-tensor ops took about a
    # fifth of a bf16 step).
    optimiser = torch.optim.Adam(model.parameters(), lr=config.lr,
                                 weight_decay=config.weight_decay, fused=True)
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimiser, gamma=config.lr_decay)
    history: list[dict] = []
    start_epoch = 0
    if config.resume and ckpt_path.is_file():
        try:
            ckpt = torch.load(ckpt_path, weights_only=True)
        except Exception as error:  # noqa: BLE001 - torch raises many types for bad files
            raise PerceptionError(f"cannot read the checkpoint ({str(error).splitlines()[0]})",
                                  path=str(ckpt_path)) from None
        saved = ckpt.get("config", {})
        for key in _RESUME_KEYS:
            if saved.get(key) != getattr(config, key):
                raise PerceptionError(f"checkpoint has {key}={saved.get(key)!r}, this run "
                                      f"{getattr(config, key)!r}; expected the same",
                                      path=str(ckpt_path), key=key)
        model.load_state_dict(ckpt["model"])
        optimiser.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        generator.set_state(ckpt["rng"]["generator"])
        history = list(ckpt["history"])
        start_epoch = int(ckpt["epoch"]) + 1

    x_train, y_train = load_split(config.data, "train", config.mode, workers=config.workers,
                                  points=config.points)
    x_val, y_val = load_split(config.data, "val", config.mode, workers=config.workers,
                              points=config.points)
    if len(x_train) == 0:
        raise PerceptionError("expected at least one scene with split 'train'",
                              path=str(Path(config.data[0]) / "index.json"))
    if start_epoch == 0 and config.input_statistics:
        model.set_input_statistics(*input_statistics(x_train))
    n_batches = -(-len(x_train) // config.batch_size)
    for epoch in range(start_epoch, config.epochs):
        started = time.perf_counter()
        model.train()
        progress = _Progress(total=n_batches, label=f"epoch {epoch + 1}/{config.epochs}",
                             enabled=not config.quiet)
        order = torch.randperm(len(x_train), generator=generator)
        running = 0.0
        lr = optimiser.param_groups[0]["lr"]
        for b in range(n_batches):
            idx = order[b * config.batch_size:(b + 1) * config.batch_size]
            xb, yb = augment(x_train[idx], y_train[idx], generator)
            if config.color_jitter:
                xb = jitter_colors(xb, generator)
            with torch.autocast("cpu", dtype=torch.bfloat16,
                                enabled=precision == "bfloat16"):
                logits = model.logits(_channels_last(xb))
            loss = weighted_bce(logits.float(), yb, alpha)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            running += (loss.item() - running) / (b + 1)
            progress.update(b + 1, running)
        scheduler.step()
        val_loss = _evaluate_loss(model, x_val, y_val, alpha=alpha,
                                  batch_size=config.batch_size)
        seconds = time.perf_counter() - started
        history.append({"epoch": epoch + 1, "train_loss": running, "val_loss": val_loss,
                        "lr": lr, "seconds": seconds, "precision": precision})
        val_text = "n/a" if val_loss is None else f"{val_loss:.4f}"
        progress.finish(f"train loss {running:.4f}  val loss {val_text}  ({seconds:.1f} s)")
        atomic_torch_save({"model": model.state_dict(), "optimizer": optimiser.state_dict(),
                      "scheduler": scheduler.state_dict(), "epoch": epoch,
                      "rng": {"torch": torch.get_rng_state(),
                              "generator": generator.get_state()},
                      "history": history, "config": asdict(config)}, ckpt_path)

    last = history[-1] if history else {}
    meta = {"epochs": config.epochs, "alpha": alpha, "seed": config.seed,
            "data": [str(d) for d in config.data], "points": config.points,
            "color_jitter": config.color_jitter, "n_train": len(x_train), "n_val": len(x_val),
            "input_mean": model.input_mean.tolist(), "input_std": model.input_std.tolist(),
            "train_loss": last.get("train_loss"), "val_loss": last.get("val_loss"),
            "optimiser": OPTIMISER.format(lr=config.lr, decay=config.lr_decay,
                                          wd=config.weight_decay),
            "precision": precision, "torch": str(torch.__version__)}
    save_weights(model, out, mode=config.mode, meta=meta)
    log = {"config": asdict(config), "parameters": count_parameters(model), "meta": meta,
           "history": history, "weights": str(out), "checkpoint": str(ckpt_path)}
    tmp_log = log_path.with_name(log_path.name + ".tmp")
    tmp_log.write_text(json.dumps(log, indent=1))
    os.replace(tmp_log, log_path)
    return log


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m perception.train",
                                     description="Trains the suction U-net (eq. 2).")
    parser.add_argument("--data", required=True, nargs="+",
                        help="dataset directories (index.json); their splits are pooled")
    parser.add_argument("--mode", required=True, choices=sorted(MODES))
    parser.add_argument("--out", required=True, help="weights file to write")
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--width", type=float, default=1.0,
                        help="channel scale; 1.0 is the paper's Table 1")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=0,
                        help="processes that load and encode scenes (0: this one)")
    parser.add_argument("--resume", action="store_true", help="continue from FILE.ckpt")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--lr-decay", type=float, default=0.8)
    parser.add_argument("--weight-decay", type=float, default=1e-4)
    parser.add_argument("--alpha", type=float, default=None,
                        help="positive weight of eq. 2 (default 5/4/2 by mode)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--precision", choices=PRECISIONS, default="auto",
                        help="bfloat16: autocast with float32 master weights; auto: "
                             "bfloat16 where the CPU supports it")
    parser.add_argument("--points", choices=POINT_ENCODINGS, default="metric",
                        help="depth and point scaling: metric (fixed metres, any box) or box "
                             "(normalised in the workspace box, the first weights')")
    parser.add_argument("--no-color-jitter", dest="color_jitter", action="store_false",
                        help="train without the colour augmentation")
    parser.add_argument("--no-input-statistics", dest="input_statistics",
                        action="store_false",
                        help="leave the inputs unstandardised (as weights from before "
                             "the standardisation were trained)")
    return parser


@cli_entry
def main(argv: list[str] | None = None) -> int:
    """CLI entry point; a user error prints one line and returns 2."""
    args = _parser().parse_args(argv)
    config = TrainConfig(**{k: v for k, v in vars(args).items()})
    log = train(config)
    last = log["history"][-1] if log["history"] else {}
    print(f"wrote {log['weights']} (train loss {last.get('train_loss')}, "
          f"val loss {last.get('val_loss')})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""A fast inference path for `SuctionUNet`: folded batch norm, channels-last, bf16.

    fast = prepare_for_inference(model, precision="auto")
    prob = fast(x)  # x (N, C, 128, 128) float32 -> (N, 1, 64, 64) float32

`prepare_for_inference` works on a copy (the model passed in is left as it
is): each conv / deconv + BatchNorm pair becomes one conv whose weights and
bias carry the batch norm's affine map (``torch.nn.utils.fusion``, a real
fold of eval-mode statistics), the weights go channels-last (NHWC, what
oneDNN's fast kernels want), and with ``precision="bfloat16"`` the forward
runs under ``torch.autocast("cpu", dtype=torch.bfloat16)`` so the convs use
the CPU's AVX-512 BF16 / AMX units. The folded weights are cast to bf16 once
(autocast would re-cast them on every call; the result is bit-identical).
The last conv (32 -> 1 channels, about 0.1% of the FLOPs) runs in float32 on
the bf16 features: bf16 logits keep 8 significant bits, which turned
near-ties of the best pixel into ties and moved the top-1 pixel by 10 px on
one of 120 scenes; with the float32 head all 120 agree within 1 px. The
sigmoid and the output are float32 whatever the precision.

``python -m perception.inference --data DIR --weights FILE --splits val test``
prints how the bf16 path agrees with eager float32 on a dataset (top-1
pixel moves, `perception.evaluate` metric differences).

``torch.jit.trace`` + ``freeze`` was tried and not kept: at width 1.0 with 2
threads it saved about 1 ms of 12 (within the noise of a shared machine) for
0.9 s of tracing at start-up.

``precision`` is ``"auto"`` (bfloat16 where `bf16_supported`, else float32),
``"float32"`` (always available) or ``"bfloat16"`` (a ValueError where the
CPU has no bf16 support). The resolved choice is `InferenceModel.precision`.
"""

import argparse
import copy
import json
from typing import Literal

import numpy as np
import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from perception.ensemble import PROBABILITY_EPS, SuctionUNetEnsemble
from perception.unet import SuctionUNet

Precision = Literal["auto", "float32", "bfloat16"]
PRECISIONS: tuple[str, ...] = ("auto", "float32", "bfloat16")

_FOLDED_BLOCKS = ("conv1", "conv2", "conv3", "conv4", "conv5", "deconv1", "conv6", "deconv2",
                  "conv7", "conv8")


def bf16_supported() -> bool:
    """Whether this CPU runs oneDNN's bf16 kernels natively (AVX-512 BF16 or AMX), now."""
    try:
        return bool(torch.backends.mkldnn.is_available()
                    and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # a build without oneDNN
        return False


def resolve_precision(precision: str) -> str:
    """``"float32"`` or ``"bfloat16"`` for a requested precision; ValueError if impossible."""
    if precision not in PRECISIONS:
        raise ValueError(f"expected precision in {list(PRECISIONS)}, got {precision!r}")
    if precision == "auto":
        return "bfloat16" if bf16_supported() else "float32"
    if precision == "bfloat16" and not bf16_supported():
        raise ValueError("precision 'bfloat16' needs a CPU with AVX-512 BF16 or AMX "
                         "(torch.ops.mkldnn._is_mkldnn_bf16_supported() is False); "
                         "use 'float32' or 'auto'")
    return precision


def fold_batch_norm(model: SuctionUNet) -> SuctionUNet:
    """An eval-mode copy of ``model`` with every BatchNorm folded into the conv before it.

    Each ``Sequential(conv, BatchNorm2d, ReLU)`` block becomes
    ``Sequential(conv', Identity, ReLU)``, conv' having weight W * g and bias
    beta - mean * g (g = gamma / sqrt(var + eps), per output channel), so the
    state-dict layout stays recognisable and the maths is the same.
    """
    folded = copy.deepcopy(model).eval()
    for name in _FOLDED_BLOCKS:
        block = getattr(folded, name)
        conv, bn = block[0], block[1]
        if not isinstance(bn, nn.BatchNorm2d):
            raise ValueError(f"{name}: expected (conv, BatchNorm2d, ReLU), got {block}")
        block[0] = fuse_conv_bn_eval(conv, bn, transpose=isinstance(conv, nn.ConvTranspose2d))
        block[1] = nn.Identity()
    for parameter in folded.parameters():
        parameter.requires_grad_(False)
    return folded


class _Float32Conv(nn.Module):
    """A conv run in float32 under bf16 autocast (the 1-channel head: bf16 logits would be
    rounded to 8 significant bits, enough to turn near-ties of the best pixel into ties)."""

    def __init__(self, conv: nn.Conv2d):
        super().__init__()
        self.conv = conv

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        with torch.autocast("cpu", enabled=False):
            return self.conv(x.float())


class InferenceModel:
    """A folded, channels-last `SuctionUNet` that maps float32 inputs to float32 probabilities."""

    def __init__(self, model: SuctionUNet, *, precision: str = "auto",
                 float32_head: bool = True):
        self.precision: str = resolve_precision(precision)
        self.float32_head = bool(float32_head)
        self.in_channels = model.in_channels
        self.width = model.width
        device = next(model.parameters()).device
        if self.precision == "bfloat16" and device.type != "cpu":
            raise ValueError(f"bfloat16 inference is for the CPU, the model is on {device}")
        self.model = fold_batch_norm(model).to(memory_format=torch.channels_last)
        if self.bf16:
            # What autocast would cast on every call, cast once (bit-identical, and
            # about 40% faster at width 1.0 than re-casting 2 M weights per frame).
            for name in _FOLDED_BLOCKS:
                getattr(self.model, name).to(torch.bfloat16)
            if self.float32_head:
                self.model.conv9 = _Float32Conv(self.model.conv9)  # float32 weights kept
            else:
                self.model.conv9.to(torch.bfloat16)

    @property
    def bf16(self) -> bool:
        return self.precision == "bfloat16"

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """Pre-sigmoid scores (N, 1, H/2, W/2), float32."""
        if x.ndim != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"expected (N, {self.in_channels}, H, W), got {tuple(x.shape)}")
        x = x.float().contiguous(memory_format=torch.channels_last)
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16,
                                                     enabled=self.bf16):
            out = self.model.logits(x)
        return out.float().contiguous()

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """Probabilities (N, 1, H/2, W/2) in 0..1, float32."""
        return torch.sigmoid(self.logits(x))

    def __repr__(self) -> str:
        return (f"InferenceModel(in_channels={self.in_channels}, width={self.width:g}, "
                f"precision={self.precision!r})")


class EnsembleInference:
    """The fast path of a `SuctionUNetEnsemble`: each member's `InferenceModel`, their
    probabilities averaged (float32)."""

    def __init__(self, ensemble: SuctionUNetEnsemble, *, precision: str = "auto"):
        self.members = [InferenceModel(m, precision=precision) for m in ensemble.members]
        self.precision: str = self.members[0].precision
        self.in_channels = ensemble.in_channels
        self.width = ensemble.width

    @property
    def bf16(self) -> bool:
        return self.precision == "bfloat16"

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """Mean probabilities (N, 1, H/2, W/2) in 0..1, float32."""
        return torch.stack([member(x) for member in self.members]).mean(dim=0)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """The logits of the mean map, float32."""
        return torch.logit(self(x), eps=PROBABILITY_EPS)

    def __repr__(self) -> str:
        return (f"EnsembleInference({len(self.members)} x in_channels={self.in_channels}, "
                f"width={self.width:g}, precision={self.precision!r})")


def prepare_for_inference(model: SuctionUNet | SuctionUNetEnsemble,
                          precision: str = "auto") -> InferenceModel | EnsembleInference:
    """The fast path for ``model`` (left unchanged) at ``precision`` (auto/float32/bfloat16);
    for an ensemble, each member's."""
    if isinstance(model, SuctionUNetEnsemble):
        return EnsembleInference(model, precision=precision)
    return InferenceModel(model, precision=precision)


# --- agreement of the precisions on a dataset ------------------------------------------------

def _top1_pixels(prob: np.ndarray) -> np.ndarray:
    """(N, 2) row, column of each (N, H, W) map's best pixel."""
    flat = prob.reshape(len(prob), -1).argmax(axis=1)
    return np.stack(np.unravel_index(flat, prob.shape[1:]), axis=1)


# Two peaks whose float32 scores differ by less than this are a tie: either is a top-1.
TOP1_TIE = 1e-3


def top1_agrees(fast: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(N,) whether each (N, H, W) ``fast`` map's best pixel is the ``reference`` map's:
    within 2 px of it, or scored by the reference within TOP1_TIE of its best (a near
    tie between two peaks, which rounding may order either way)."""
    fast, reference = np.asarray(fast), np.asarray(reference)
    picked = _top1_pixels(fast)
    moved = np.abs(picked - _top1_pixels(reference)).max(axis=1)
    scored = reference[np.arange(len(reference)), picked[:, 0], picked[:, 1]]
    best = reference.reshape(len(reference), -1).max(axis=1)
    return (moved <= 2) | (scored >= best - TOP1_TIE)


def _metric_deltas(a: dict, b: dict, prefix: str = "") -> dict[str, float]:
    """|a - b| for every number in two nested metric dicts (PR curves left out)."""
    deltas = {}
    for key, value in a.items():
        name = f"{prefix}{key}"
        if key == "pr_curve":
            continue
        if isinstance(value, dict):
            deltas.update(_metric_deltas(value, b[key], prefix=f"{name}."))
        elif isinstance(value, (int, float)) and isinstance(b[key], (int, float)):
            deltas[name] = abs(float(value) - float(b[key]))
    return deltas


def compare_precisions(model: SuctionUNet, x: np.ndarray, masks: np.ndarray | None = None,
                       *, batch_size: int = 8) -> dict:
    """bf16 fast path against eager float32 on encoded inputs (N, C, 128, 128).

    Returns the share of inputs whose top-1 pixel moved at most 2 px, the share
    whose top-1 agrees (:func:`top1_agrees`: or is a near tie), the largest move,
    the largest probability difference and, with the 64x64
    ``masks``, the largest difference of any `perception.evaluate` metric.
    """
    from perception.evaluate import predict, score_maps  # evaluate is heavier to import

    fast = prepare_for_inference(model, precision="bfloat16")
    f32 = predict(model, x, batch_size=batch_size)
    bf16 = predict(fast, x, batch_size=batch_size)
    moved = np.abs(_top1_pixels(bf16) - _top1_pixels(f32)).max(axis=1)
    report = {"n": len(x), "top1_within_2px": float(np.mean(moved <= 2)),
              "top1_agrees": float(np.mean(top1_agrees(bf16, f32))),
              "top1_max_px": int(moved.max()), "max_abs_prob_diff":
              float(np.abs(bf16 - f32).max()), "bit_identical": bool(np.array_equal(bf16, f32))}
    if masks is not None:
        scores_f32 = score_maps(f32, masks)
        deltas = _metric_deltas(score_maps(bf16, masks), scores_f32)
        worst = max(deltas, key=deltas.get)
        report.update({"max_metric_diff": deltas[worst], "worst_metric": worst,
                       "top1_float32": scores_f32["raw"]["top1"]})
    return report


def main(argv: list[str] | None = None) -> int:
    """Prints how bf16 agrees with float32 on a dataset's splits (JSON)."""
    from perception.encoding import encode_scene, load_scene, points_encoding, split_entries
    from perception.unet import load_weights

    parser = argparse.ArgumentParser(
        prog="python -m perception.inference", description=main.__doc__,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--data", required=True, help="dataset directory (index.json)")
    parser.add_argument("--weights", required=True, help="weights file")
    parser.add_argument("--splits", nargs="+", default=["test"], help="splits to score")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    model, mode, meta = load_weights(args.weights)
    entries = [e for split in args.splits for e in split_entries(args.data, split)]
    pairs = [encode_scene(load_scene(args.data, e), mode, points=points_encoding(meta))[:2]
             for e in entries]
    if not pairs:
        raise SystemExit(f"error: no scenes in splits {args.splits} of {args.data}")
    x = np.stack([p[0] for p in pairs])
    masks = np.stack([p[1] for p in pairs])
    print(json.dumps({"weights": args.weights, "splits": args.splits,
                      **compare_precisions(model, x, masks)}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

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
The sigmoid and the output are float32 whatever the precision.

``torch.jit.trace`` + ``freeze`` was tried and not kept: at width 1.0 with 2
threads it saved about 1 ms of 12 (within the noise of a shared machine) for
0.9 s of tracing at start-up.

``precision`` is ``"auto"`` (bfloat16 where `bf16_supported`, else float32),
``"float32"`` (always available) or ``"bfloat16"`` (a ValueError where the
CPU has no bf16 support). The resolved choice is `InferenceModel.precision`.
"""

import copy
from typing import Literal

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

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


class InferenceModel:
    """A folded, channels-last `SuctionUNet` that maps float32 inputs to float32 probabilities."""

    def __init__(self, model: SuctionUNet, *, precision: str = "auto"):
        self.precision: str = resolve_precision(precision)
        self.in_channels = model.in_channels
        self.width = model.width
        device = next(model.parameters()).device
        if self.precision == "bfloat16" and device.type != "cpu":
            raise ValueError(f"bfloat16 inference is for the CPU, the model is on {device}")
        self.model = fold_batch_norm(model).to(memory_format=torch.channels_last)
        if self.bf16:
            # What autocast would cast on every call, cast once (bit-identical, and
            # about 40% faster at width 1.0 than re-casting 2 M weights per frame).
            self.model = self.model.to(torch.bfloat16)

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


def prepare_for_inference(model: SuctionUNet, precision: str = "auto") -> InferenceModel:
    """The fast path for ``model`` (left unchanged) at ``precision`` (auto/float32/bfloat16)."""
    return InferenceModel(model, precision=precision)

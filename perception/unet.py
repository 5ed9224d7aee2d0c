"""The suction-region U-net of Shao & Hu, Table 1, and its weights files.

Layout at width 1.0 (128x128 input, 64x64 output; every conv 'same' padded,
each conv and deconv but the last followed by BatchNorm + ReLU; C is the
number of input channels, 3/4/6 for rgb/rgbd/rgbpoints):

=====  ==============  ==========  ======  ===========  ===========================
 #     layer           kernel      stride  out ch       resolution (in -> out)
=====  ==============  ==========  ======  ===========  ===========================
 1     conv1           11x11       1       28           128 -> 128
 2     conv2           7x7         1       64           128 -> 128
 3     max-pool1       2x2         2       64           128 -> 64
 4     conv3           5x5         1       64           64  (skip B)
 5     max-pool2       2x2         2       64           64 -> 32
 6     conv4           3x3         1       128          32  (skip A)
 7     max-pool3       2x2         2       128          32 -> 16
 8     conv5           3x3         1       192          16
 9     deconv1         2x2         2       192          16 -> 32, concat skip A: 320
 10    conv6 (224)     3x3         1       224          32
 11    deconv2         2x2         2       224          32 -> 64, concat skip B: 288
 12    conv7 (176)     3x3         1       176          64
 13    conv8 (32)      3x3         1       32           64
 14    conv9 (1)       5x5         1       1            64 -> logits, sigmoid
=====  ==============  ==========  ======  ===========  ===========================

The paper's table names two layers "convolution5"; here they are conv5 and
conv6, and its convolution6..8 are conv7..9. The output is at 64x64 because
there are three poolings and two deconvolutions. Skips concatenate
[deconv output, encoder features].

Size at width 1.0 (``python -m perception.unet`` prints this table):

=========  ==========  ==========  =============
mode       in ch       params      GFLOPs/frame
=========  ==========  ==========  =============
rgb        3           1,998,893   10.28
rgbd       4           2,002,281   10.39
rgbpoints  6           2,009,057   10.61
=========  ==========  ==========  =============

(Parameters include BatchNorm's; FLOPs = 2 x multiply-adds of the convs and
deconvs.) ``width`` scales every channel count but the output's: width 0.5
has 0.50 M parameters and 2.65-2.82 GFLOPs, width 0.25 0.13 M and 0.71-0.79.

Weights files are ``torch.save`` dicts: ``state_dict``, ``mode``,
``in_channels``, ``width`` and ``meta``; `load_weights` reads them with
``weights_only=True`` and checks them.
"""

import argparse
import json
import os
import re
import tempfile
from pathlib import Path

import torch
from torch import nn

from perception.encoding import INPUT_SIZE, MODES, PerceptionError

# (name, kind, out channels, kernel); "pool" entries have no channels.
TABLE_1: tuple[tuple[str, str, int, int], ...] = (
    ("conv1", "conv", 28, 11),
    ("conv2", "conv", 64, 7),
    ("pool1", "pool", 0, 2),
    ("conv3", "conv", 64, 5),
    ("pool2", "pool", 0, 2),
    ("conv4", "conv", 128, 3),
    ("pool3", "pool", 0, 2),
    ("conv5", "conv", 192, 3),
    ("deconv1", "deconv", 192, 2),
    ("conv6", "conv", 224, 3),
    ("deconv2", "deconv", 224, 2),
    ("conv7", "conv", 176, 3),
    ("conv8", "conv", 32, 3),
    ("conv9", "conv", 1, 5),
)


def scaled_channels(channels: int, width: float) -> int:
    """A Table 1 channel count scaled by ``width`` (at least 2)."""
    return max(2, int(round(channels * width)))


def _conv_bn(c_in: int, c_out: int, kernel: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


def _deconv_bn(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.ConvTranspose2d(c_in, c_out, 2, stride=2, bias=False),
        nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


class SuctionUNet(nn.Module):
    """Table 1's U-net: (B, C, 128, 128) in 0..1 -> (B, 1, 64, 64) suction probabilities.

    Each input channel is first standardised, (x - input_mean) / input_std, with the
    training data's per-channel statistics (buffers saved with the weights; 0 and 1,
    i.e. none, until :meth:`set_input_statistics`). A point channel's few millimetres of
    curvature are then as large to conv1 as a colour edge, and survive its bf16 cast.
    """

    def __init__(self, in_channels: int, width: float = 1.0):
        super().__init__()
        if in_channels < 1 or not width > 0:
            raise ValueError(f"expected in_channels >= 1 and width > 0, got {in_channels}, "
                             f"{width}")
        self.in_channels = int(in_channels)
        self.width = float(width)
        c = {name: scaled_channels(ch, width) for name, kind, ch, _ in TABLE_1 if ch}
        self.conv1 = _conv_bn(in_channels, c["conv1"], 11)
        self.conv2 = _conv_bn(c["conv1"], c["conv2"], 7)
        self.conv3 = _conv_bn(c["conv2"], c["conv3"], 5)
        self.conv4 = _conv_bn(c["conv3"], c["conv4"], 3)
        self.conv5 = _conv_bn(c["conv4"], c["conv5"], 3)
        self.deconv1 = _deconv_bn(c["conv5"], c["deconv1"])
        self.conv6 = _conv_bn(c["deconv1"] + c["conv4"], c["conv6"], 3)
        self.deconv2 = _deconv_bn(c["conv6"], c["deconv2"])
        self.conv7 = _conv_bn(c["deconv2"] + c["conv3"], c["conv7"], 3)
        self.conv8 = _conv_bn(c["conv7"], c["conv8"], 3)
        self.conv9 = nn.Conv2d(c["conv8"], 1, 5, padding=2)
        self.pool = nn.MaxPool2d(2, 2)
        self.register_buffer("input_mean", torch.zeros(in_channels))
        self.register_buffer("input_std", torch.ones(in_channels))

    def set_input_statistics(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Sets the per-channel standardisation (C,) of the inputs; std must be > 0."""
        mean = torch.as_tensor(mean, dtype=torch.float32).reshape(-1)
        std = torch.as_tensor(std, dtype=torch.float32).reshape(-1)
        if mean.numel() != self.in_channels or std.numel() != self.in_channels \
                or not bool(torch.all(std > 0)):
            raise ValueError(f"expected {self.in_channels} means and positive stds, got "
                             f"{mean.tolist()} and {std.tolist()}")
        self.input_mean.copy_(mean)
        self.input_std.copy_(std)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """Pre-sigmoid scores (B, 1, H/2, W/2), for a numerically stable loss."""
        x = (x - self.input_mean.view(1, -1, 1, 1)) / self.input_std.view(1, -1, 1, 1)
        x = self.conv2(self.conv1(x))
        skip_b = self.conv3(self.pool(x))
        skip_a = self.conv4(self.pool(skip_b))
        x = self.conv5(self.pool(skip_a))
        x = self.conv6(torch.cat([self.deconv1(x), skip_a], dim=1))
        x = self.conv7(torch.cat([self.deconv2(x), skip_b], dim=1))
        return self.conv9(self.conv8(x))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Probabilities (B, 1, H/2, W/2) in 0..1."""
        return torch.sigmoid(self.logits(x))


def count_parameters(model: nn.Module) -> int:
    """Trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def count_flops(model: nn.Module, *, in_channels: int, size: int = INPUT_SIZE) -> int:
    """FLOPs (2 x multiply-adds) of the convs and deconvs for one size x size frame."""
    total = 0

    def hook(module: nn.Module, inputs: tuple, output: torch.Tensor) -> None:
        nonlocal total
        kh, kw = module.kernel_size
        c_in = module.in_channels // module.groups
        if isinstance(module, nn.ConvTranspose2d):
            total += 2 * inputs[0].numel() * module.out_channels * kh * kw // module.groups
        else:
            total += 2 * output.numel() * c_in * kh * kw

    handles = [m.register_forward_hook(hook) for m in model.modules()
               if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d))]
    try:
        was_training = model.training
        model.eval()
        with torch.no_grad():
            model(torch.zeros(1, in_channels, size, size))
        model.train(was_training)
    finally:
        for handle in handles:
            handle.remove()
    return total


# --- weights files -------------------------------------------------------------------------

def atomic_torch_save(obj: object, path: str | Path) -> None:
    """torch.save to a temporary file beside ``path``, then os.replace (never half-written)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    os.close(fd)
    try:
        os.chmod(tmp, 0o644)
        torch.save(obj, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def save_weights(model: SuctionUNet, path: str | Path, *, mode: str,
                 meta: dict | None = None) -> None:
    """Writes a weights file atomically; ``meta`` is kept as JSON types (weights_only-safe)."""
    if MODES.get(mode) != model.in_channels:
        raise ValueError(f"mode {mode!r} does not match a {model.in_channels}-channel model")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
               "mode": mode, "in_channels": model.in_channels, "width": model.width,
               "meta": json.loads(json.dumps(meta or {}, default=str))}  # plain types only
    atomic_torch_save(payload, path)


_INPUT_STATISTICS = ("input_mean", "input_std")  # weights from before have none: identity


def _first_line(error: BaseException) -> str:
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(error)).strip().splitlines()
    return text[0].strip().split(". ")[0] if text else type(error).__name__  # not torch's advice


def load_weights(path: str | Path, *, mode: str | None = None,
                 device: str = "cpu") -> tuple[SuctionUNet, str, dict]:
    """Loads a weights file: (model in eval mode, its input mode, its meta). A file of
    several networks (`perception.ensemble`) loads as a `SuctionUNetEnsemble`.

    Raises PerceptionError (a ValueError) with one line naming the file if it is
    missing, unreadable, not a weights dict, or does not match its mode, its
    width or the expected ``mode``.
    """
    where = str(path)
    path = Path(path)
    if not path.is_file():
        raise PerceptionError("weights file not found; expected a file written by "
                              "perception.train", path=where)
    try:
        payload = torch.load(path, map_location=device, weights_only=True)
    except Exception as error:  # noqa: BLE001 - torch raises many types for bad files
        raise PerceptionError(f"cannot read weights ({_first_line(error)}); expected a "
                              "torch.save file written by perception.train", path=where) from None
    if isinstance(payload, dict) and "members" in payload:
        from perception.ensemble import ensemble_from_payload  # it builds on this module

        return ensemble_from_payload(payload, where=where, mode=mode, device=device)
    return network_from_payload(payload, where=where, mode=mode, device=device)


def network_from_payload(payload: object, *, where: str, mode: str | None = None,
                         device: str = "cpu") -> tuple[SuctionUNet, str, dict]:
    """One network from a loaded weights dict: (model in eval mode, its mode, its meta).

    Raises PerceptionError naming ``where`` if the dict does not hold a SuctionUNet of
    its stated mode and width, or its mode is not ``mode``.
    """
    required = ("state_dict", "mode", "in_channels", "width")
    if not isinstance(payload, dict) or any(k not in payload for k in required):
        raise PerceptionError(f"expected a dict with keys {list(required)}", path=where)
    file_mode, in_channels, width = payload["mode"], payload["in_channels"], payload["width"]
    if file_mode not in MODES:
        raise PerceptionError(f"expected a mode in {sorted(MODES)}, got {file_mode!r}",
                              path=where, key="mode")
    if in_channels != MODES[file_mode]:
        raise PerceptionError(f"mode {file_mode!r} needs {MODES[file_mode]} input channels, "
                              f"got {in_channels}", path=where, key="in_channels")
    if mode is not None and file_mode != mode:
        raise PerceptionError(f"expected weights for mode {mode!r}, got {file_mode!r}",
                              path=where, key="mode")
    if not isinstance(width, (int, float)) or not width > 0:
        raise PerceptionError(f"expected a positive width, got {width!r}", path=where,
                              key="width")
    model = SuctionUNet(int(in_channels), float(width))
    state = payload["state_dict"]
    if not isinstance(state, dict):
        raise PerceptionError("expected a state_dict mapping names to tensors", path=where,
                              key="state_dict")
    expected = model.state_dict()
    if not any(name in state for name in _INPUT_STATISTICS):  # a file from before them
        state = {**state, **{name: expected[name] for name in _INPUT_STATISTICS}}
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise PerceptionError(
            f"state_dict does not match a width-{width} SuctionUNet: {len(missing)} missing "
            f"(e.g. {missing[:1]}), {len(unexpected)} unexpected (e.g. {unexpected[:1]})",
            path=where, key="state_dict")
    for name, tensor in expected.items():
        if not isinstance(state[name], torch.Tensor) or state[name].shape != tensor.shape:
            got = getattr(state[name], "shape", type(state[name]).__name__)
            raise PerceptionError(
                f"state_dict[{name!r}] has shape {tuple(got)}, expected {tuple(tensor.shape)} "
                f"for a width-{width} {in_channels}-channel SuctionUNet", path=where,
                key="state_dict")
    model.load_state_dict(state)
    model.to(device).eval()
    meta = payload.get("meta") if isinstance(payload.get("meta"), dict) else {}
    return model, file_mode, meta


def main(argv: list[str] | None = None) -> None:
    """Prints parameters and FLOPs per mode and width as a Markdown table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--widths", type=float, nargs="+", default=[1.0, 0.5, 0.25])
    args = parser.parse_args(argv)
    print("| mode | in ch | width | params | GFLOPs/frame |")
    print("|---|---|---|---|---|")
    for width in args.widths:
        for mode, channels in MODES.items():
            model = SuctionUNet(channels, width)
            flops = count_flops(model, in_channels=channels)
            print(f"| {mode} | {channels} | {width:g} | {count_parameters(model):,} | "
                  f"{flops / 1e9:.2f} |")


if __name__ == "__main__":
    main()

"""Tests for perception.unet: Table 1's layout, shapes, width scaling and weights files."""

import pytest
import torch
from torch import nn

from perception.encoding import MODES, PerceptionError
from perception.unet import (
    TABLE_1,
    SuctionUNet,
    count_flops,
    count_parameters,
    load_weights,
    main,
    save_weights,
)


def _convs(model: SuctionUNet) -> list[tuple[str, str, int, int, int]]:
    """(name, kind, in, out, kernel) of every conv / deconv, in forward order."""
    rows = []
    for name in ("conv1", "conv2", "conv3", "conv4", "conv5", "deconv1", "conv6", "deconv2",
                 "conv7", "conv8", "conv9"):
        block = getattr(model, name)
        layer = block if isinstance(block, nn.Conv2d) else block[0]
        kind = "deconv" if isinstance(layer, nn.ConvTranspose2d) else "conv"
        rows.append((name, kind, layer.in_channels, layer.out_channels, layer.kernel_size[0]))
    return rows


def test_layout_is_table_1_at_width_1():
    model = SuctionUNet(6)
    rows = _convs(model)
    table = [(kind, ch, k) for _, kind, ch, k in TABLE_1 if kind != "pool"]
    assert [(kind, out, k) for _, kind, _, out, k in rows] == table
    assert [row[3] for row in rows] == [28, 64, 64, 128, 192, 192, 224, 224, 176, 32, 1]
    ins = {name: c_in for name, _, c_in, _, _ in rows}
    assert ins["conv1"] == 6
    assert ins["conv6"] == 192 + 128  # deconv1 + conv4 skip at 32x32
    assert ins["conv7"] == 224 + 64  # deconv2 + conv3 skip at 64x64
    assert model.deconv1[0].stride == (2, 2) and model.deconv2[0].stride == (2, 2)
    # BatchNorm + ReLU after every conv but the last; the last has a bias.
    for name in ("conv1", "conv5", "deconv2", "conv8"):
        assert isinstance(getattr(model, name)[1], nn.BatchNorm2d)
        assert isinstance(getattr(model, name)[2], nn.ReLU)
    assert isinstance(model.conv9, nn.Conv2d) and model.conv9.bias is not None


def test_parameters_and_flops_at_paper_width():
    assert count_parameters(SuctionUNet(3)) == 1_998_893
    assert count_parameters(SuctionUNet(6)) == 2_009_057
    flops = count_flops(SuctionUNet(3), in_channels=3)
    assert flops == pytest.approx(10.28e9, rel=0.01)
    half = count_flops(SuctionUNet(3, width=0.5), in_channels=3)
    assert 0.2 < half / flops < 0.3


@pytest.mark.parametrize("mode", sorted(MODES))
def test_128_in_64_out_probabilities_and_logits(mode):
    torch.manual_seed(0)
    model = SuctionUNet(MODES[mode], width=0.25).eval()
    x = torch.rand(2, MODES[mode], 128, 128)
    with torch.no_grad():
        prob = model(x)
        logits = model.logits(x)
    assert prob.shape == (2, 1, 64, 64)
    assert torch.all((prob > 0) & (prob < 1))
    torch.testing.assert_close(prob, torch.sigmoid(logits))


def test_width_scales_channels_and_gradients_flow():
    model = SuctionUNet(4, width=0.25)
    assert model.conv1[0].out_channels == 7 and model.conv7[0].out_channels == 44
    x = torch.rand(2, 4, 128, 128)
    model.logits(x).mean().backward()
    assert model.conv1[0].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError):
        SuctionUNet(3, width=0)


def test_weights_roundtrip(tmp_path):
    torch.manual_seed(1)
    model = SuctionUNet(4, width=0.25).eval()
    path = tmp_path / "w.pt"
    save_weights(model, path, mode="rgbd", meta={"epochs": 3, "torch": torch.__version__})
    loaded, mode, meta = load_weights(path)
    assert mode == "rgbd" and meta["epochs"] == 3 and isinstance(meta["torch"], str)
    assert not loaded.training and loaded.width == 0.25
    x = torch.rand(1, 4, 128, 128)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x), model(x))
    with pytest.raises(ValueError, match="does not match"):
        save_weights(model, path, mode="rgb")


def _bad(path, payload) -> str:
    torch.save(payload, path)
    with pytest.raises(PerceptionError) as error:
        load_weights(path)
    message = str(error.value)
    assert str(path) in message and "\n" not in message
    return message


def test_bad_weights_files_raise_one_line_errors(tmp_path):
    good = SuctionUNet(3, width=0.25)
    state = good.state_dict()
    path = tmp_path / "bad.pt"
    with pytest.raises(PerceptionError, match="not found") as error:
        load_weights(tmp_path / "missing.pt")
    assert isinstance(error.value, ValueError) and "missing.pt" in str(error.value)
    path.write_bytes(b"not a torch file at all")
    with pytest.raises(PerceptionError, match="cannot read weights"):
        load_weights(path)
    base = {"state_dict": state, "mode": "rgb", "in_channels": 3, "width": 0.25}
    assert "expected a dict" in _bad(path, {"state_dict": state})
    assert "mode" in _bad(path, {**base, "mode": "depth"})
    assert "needs 3 input channels" in _bad(path, {**base, "in_channels": 6})
    assert "shape" in _bad(path, {**base, "width": 0.5})
    assert "missing" in _bad(path, {**base, "state_dict": {"conv1.0.weight": state[
        "conv1.0.weight"]}})
    torch.save(base, path)
    with pytest.raises(PerceptionError, match="expected weights for mode 'rgbpoints'"):
        load_weights(path, mode="rgbpoints")


def test_main_prints_the_size_table(capsys):
    main(["--widths", "1.0"])
    out = capsys.readouterr().out
    assert "| rgb | 3 | 1 | 1,998,893 | 10.28 |" in out


def test_input_standardisation_is_applied_saved_and_absent_in_old_files(tmp_path):
    torch.manual_seed(0)
    model = SuctionUNet(6, width=0.25).eval()
    x = torch.rand(2, 6, 128, 128)
    mean, std = torch.rand(6), 0.1 + torch.rand(6)
    plain = model((x - mean.view(1, -1, 1, 1)) / std.view(1, -1, 1, 1))
    model.set_input_statistics(mean, std)
    assert torch.allclose(model(x), plain, atol=1e-6)
    path = tmp_path / "w.pt"
    save_weights(model, path, mode="rgbpoints")
    loaded, _, _ = load_weights(path)
    assert torch.allclose(loaded(x), plain, atol=1e-6)
    # A file written before the standardisation existed has no statistics: identity.
    payload = torch.load(path, weights_only=True)
    for name in ("input_mean", "input_std"):
        del payload["state_dict"][name]
    torch.save(payload, path)
    old, _, _ = load_weights(path)
    assert old.input_mean.tolist() == [0.0] * 6 and old.input_std.tolist() == [1.0] * 6
    with pytest.raises(ValueError, match="positive stds"):
        model.set_input_statistics(mean, torch.zeros(6))

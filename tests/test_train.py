"""Tests for perception.train: eq. 2, augmentation, the loop, checkpoints and resume."""

import json

import numpy as np
import pytest
import torch

from perception.bench_detector import write_synthetic_dataset
from perception.encoding import PerceptionError
from perception.inference import bf16_supported
from perception.train import (
    ALPHA,
    TrainConfig,
    augment,
    input_statistics,
    jitter_colors,
    load_split,
    main,
    train,
    weighted_bce,
)
from perception.unet import load_weights


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """6 synthetic 640x480 scenes of discs: 4 train, 1 val, 1 test."""
    return write_synthetic_dataset(tmp_path_factory.mktemp("data"), n_scenes=6, seed=1)


def _config(dataset, out, **kwargs) -> TrainConfig:
    defaults = {"mode": "rgbpoints", "epochs": 2, "batch_size": 2, "width": 0.25,
                "quiet": True}
    return TrainConfig(data=str(dataset), out=str(out), **{**defaults, **kwargs})


def test_weighted_bce_is_eq_2():
    logits = torch.tensor([[-2.0, 0.5], [3.0, -0.1]])
    y = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    p = torch.sigmoid(logits)
    expected = (-4.0 * y * torch.log(p) - (1 - y) * torch.log(1 - p)).mean()
    torch.testing.assert_close(weighted_bce(logits, y, 4.0), expected)
    big = torch.tensor([100.0, -100.0])  # stable where log(sigmoid) would underflow
    assert torch.isfinite(weighted_bce(big, torch.tensor([0.0, 1.0]), 2.0))
    # The paper's alphas; the curvature input (ours) keeps RGB-Points'.
    assert ALPHA == {"rgb": 5.0, "rgbd": 4.0, "rgbpoints": 2.0, "rgbpoints_curvature": 2.0}


def test_augment_transforms_input_and_target_alike():
    gen = torch.Generator().manual_seed(0)
    y = torch.rand(16, 1, 64, 64)
    x = torch.cat([y.repeat_interleave(2, -1).repeat_interleave(2, -2),
                   torch.rand(16, 2, 128, 128)], dim=1)
    xa, ya = augment(x, y, gen)
    torch.testing.assert_close(xa[:, :1, ::2, ::2], ya)
    changed = [not torch.equal(ya[i], y[i]) for i in range(16)]
    assert 8 <= sum(changed) < 16  # most, but not all (identity has chance 1/16 each)


def test_load_split_encodes_scenes(dataset):
    x, y = load_split(dataset, "train", "rgbd")
    assert x.shape == (4, 4, 128, 128) and y.shape == (4, 1, 64, 64)
    assert set(torch.unique(y).tolist()) == {0.0, 1.0}
    x2, _ = load_split(dataset, "train", "rgbd", workers=2)
    torch.testing.assert_close(x, x2)


def test_several_datasets_pool_their_splits(dataset, tmp_path):
    other = write_synthetic_dataset(tmp_path / "other", n_scenes=6, seed=4)
    x, y = load_split([dataset, other], "train", "rgb")
    x1, _ = load_split(dataset, "train", "rgb")
    assert len(x) == 8 and len(y) == 8
    torch.testing.assert_close(x[:4], x1)


def test_color_jitter_changes_only_the_colour_channels():
    generator = torch.Generator().manual_seed(0)
    x = torch.rand(6, 6, 16, 16)
    jittered = jitter_colors(x, generator)
    assert jittered.shape == x.shape
    torch.testing.assert_close(jittered[:, 3:], x[:, 3:])  # the points are kept
    assert (jittered[:, :3] - x[:, :3]).abs().mean() > 0.01
    assert jittered.min() >= 0.0 and jittered.max() <= 1.0
    again = jitter_colors(x, torch.Generator().manual_seed(0))
    torch.testing.assert_close(jittered, again)  # from the generator alone


def test_bad_point_encoding_is_a_user_error(dataset, tmp_path):
    with pytest.raises(PerceptionError, match="--points"):
        train(_config(dataset, tmp_path / "w.pt", points="cube"))


def test_train_writes_weights_log_and_checkpoint(dataset, tmp_path):
    out = tmp_path / "w.pt"
    log = train(_config(dataset, out))
    model, mode, meta = load_weights(out, mode="rgbpoints")
    assert mode == "rgbpoints" and model.width == 0.25 and meta["alpha"] == 2.0
    assert meta["n_train"] == 4 and meta["n_val"] == 1
    assert meta["points"] == "metric" and meta["color_jitter"] is True
    # The input standardisation is the train split's, saved with the weights.
    x_train, _ = load_split(str(dataset), "train", "rgbpoints")
    mean, std = input_statistics(x_train)
    assert torch.allclose(model.input_mean, mean) and torch.allclose(model.input_std, std)
    assert meta["input_mean"] == pytest.approx(mean.tolist(), abs=1e-6)
    assert float(std[3:].min()) < 0.5 and float(std[:3].min()) > 0  # points vary less
    on_disk = json.loads((tmp_path / "w.pt.log.json").read_text())
    assert [h["epoch"] for h in on_disk["history"]] == [1, 2] == [h["epoch"]
                                                                   for h in log["history"]]
    assert all(h["val_loss"] is not None and np.isfinite(h["val_loss"])
               for h in on_disk["history"])
    assert on_disk["history"][1]["lr"] == pytest.approx(0.8e-3)  # ExponentialLR 0.8
    ckpt = torch.load(tmp_path / "w.pt.ckpt", weights_only=True)
    assert {"model", "optimizer", "scheduler", "epoch", "rng", "history"} <= set(ckpt)
    assert ckpt["epoch"] == 1
    assert not list(tmp_path.glob("*.tmp"))


def test_no_input_statistics_leaves_the_inputs_as_they_are(dataset, tmp_path):
    out = tmp_path / "plain.pt"
    train(_config(dataset, out, epochs=1, input_statistics=False))
    model, _, meta = load_weights(out)
    assert model.input_mean.tolist() == [0.0] * 6 == meta["input_mean"]
    assert model.input_std.tolist() == [1.0] * 6


def test_input_statistics_are_per_channel_over_every_pixel():
    x = torch.zeros(2, 3, 4, 4)
    x[:, 0] = 1.0  # constant: its std is floored
    x[0, 1], x[1, 1] = 0.0, 2.0
    mean, std = input_statistics(x)
    assert mean.tolist() == pytest.approx([1.0, 1.0, 0.0])
    assert std.tolist() == pytest.approx([1e-3, (32 / 31) ** 0.5, 1e-3])


def test_resume_continues_exactly(dataset, tmp_path):
    straight = tmp_path / "straight.pt"
    resumed = tmp_path / "resumed.pt"
    train(_config(dataset, straight, epochs=2, mode="rgb"))
    train(_config(dataset, resumed, epochs=1, mode="rgb"))
    log = train(_config(dataset, resumed, epochs=2, mode="rgb", resume=True))
    assert [h["epoch"] for h in log["history"]] == [1, 2]
    a = torch.load(straight, weights_only=True)["state_dict"]
    b = torch.load(resumed, weights_only=True)["state_dict"]
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=0, atol=1e-6)
    with pytest.raises(PerceptionError, match="width"):
        train(_config(dataset, resumed, epochs=3, mode="rgb", width=0.5, resume=True))


def test_loss_decreases_when_overfitting(dataset, tmp_path):
    log = train(_config(dataset, tmp_path / "o.pt", epochs=12, batch_size=2, lr_decay=0.9,
                        seed=3))
    losses = [h["train_loss"] for h in log["history"]]
    assert losses[-1] < 0.6 * losses[0]


def test_cli(dataset, tmp_path, capsys):
    out = tmp_path / "cli.pt"
    assert main(["--data", str(dataset), "--mode", "rgb", "--out", str(out), "--epochs", "1",
                 "--width", "0.25", "--batch-size", "4"]) == 0
    captured = capsys.readouterr()
    assert out.is_file() and "wrote" in captured.out
    assert "epoch 1/1" in captured.err and "\r" in captured.err  # the progress line
    assert main(["--data", str(tmp_path / "nowhere"), "--mode", "rgb", "--out",
                 str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "index.json" in err and "\n" not in err


def test_precision_is_resolved_logged_and_validated(dataset, tmp_path, monkeypatch):
    import perception.inference as inference

    log = train(_config(dataset, tmp_path / "f.pt", epochs=1, precision="float32"))
    assert log["meta"]["precision"] == "float32"
    assert log["history"][0]["precision"] == "float32"
    monkeypatch.setattr(inference, "bf16_supported", lambda: False)
    log = train(_config(dataset, tmp_path / "a.pt", epochs=1, precision="auto"))
    assert log["meta"]["precision"] == "float32"
    with pytest.raises(PerceptionError, match="precision"):
        train(_config(dataset, tmp_path / "b.pt", epochs=1, precision="bfloat16"))
    with pytest.raises(PerceptionError, match="precision"):
        train(_config(dataset, tmp_path / "c.pt", epochs=1, precision="half"))


@pytest.mark.skipif(not bf16_supported(), reason="CPU has no bf16 support")
def test_bfloat16_training_autocasts_with_float32_master_weights(dataset, tmp_path,
                                                                 monkeypatch):
    """Under bf16 the convs run in bf16; the weights stay float32; it learns like float32."""
    import perception.train as train_module

    seen: list[torch.dtype] = []
    real_logits = train_module.SuctionUNet.logits

    def spy(self, x):
        out = real_logits(self, x)
        if self.training:
            seen.append(out.dtype)
        return out

    monkeypatch.setattr(train_module.SuctionUNet, "logits", spy)
    logs = {p: train(_config(dataset, tmp_path / f"{p}.pt", epochs=2, precision=p, seed=5))
            for p in ("bfloat16", "float32")}
    monkeypatch.undo()
    assert logs["bfloat16"]["meta"]["precision"] == "bfloat16"
    n = len(seen) // 2
    assert seen[:n] == [torch.bfloat16] * n and seen[n:] == [torch.float32] * n
    model, _, _ = load_weights(tmp_path / "bfloat16.pt")
    assert all(p.dtype == torch.float32 for p in model.parameters())
    a = torch.load(tmp_path / "bfloat16.pt", weights_only=True)["state_dict"]
    b = torch.load(tmp_path / "float32.pt", weights_only=True)["state_dict"]
    assert any(not torch.equal(a[k], b[k]) for k in a)  # the bf16 run really differed
    for p in logs:
        losses = [h["train_loss"] for h in logs[p]["history"]]
        assert losses[-1] < losses[0]
    val = {p: logs[p]["history"][-1]["val_loss"] for p in logs}
    assert val["bfloat16"] == pytest.approx(val["float32"], rel=0.25)


def test_cli_precision_option(capsys):
    from perception.train import _parser

    assert _parser().parse_args(["--data", "d", "--mode", "rgb", "--out", "o"]).precision \
        == "auto"
    with pytest.raises(SystemExit):
        _parser().parse_args(["--data", "d", "--mode", "rgb", "--out", "o",
                              "--precision", "fp16"])

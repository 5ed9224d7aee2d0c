"""Tests for perception.ensemble: a file of several networks runs as their mean map."""

import numpy as np
import pytest
import torch

from perception.bench_detector import make_red_threshold_model
from perception.ensemble import SuctionUNetEnsemble, main, write_ensemble
from perception.inference import prepare_for_inference
from perception.unet import SuctionUNet, load_weights, save_weights
from tests.test_detector import _detector, _fix, _frame


def _save(tmp_path, name: str, model: SuctionUNet, *, mode: str = "rgbpoints",
          meta: dict | None = None):
    path = tmp_path / name
    save_weights(model.eval(), path, mode=mode, meta={"points": "metric", **(meta or {})})
    return path


@pytest.fixture
def two_networks(tmp_path):
    torch.manual_seed(3)
    return [_save(tmp_path, f"seed{i}.pt", SuctionUNet(6, 0.25), meta={"seed": i})
            for i in range(2)]


def test_the_file_loads_as_the_mean_of_its_members(two_networks, tmp_path):
    out = tmp_path / "ensemble.pt"
    assert main([*map(str, two_networks), "--out", str(out)]) == 0
    ensemble, mode, meta = load_weights(out)
    assert isinstance(ensemble, SuctionUNetEnsemble) and mode == "rgbpoints"
    assert meta["points"] == "metric" and meta["member_seeds"] == [0, 1]
    x = torch.rand(3, 6, 128, 128)
    with torch.no_grad():
        members = [load_weights(p)[0](x) for p in two_networks]
        mean = (members[0] + members[1]) / 2
        assert not torch.allclose(members[0], members[1], atol=1e-3)  # they do differ
        assert torch.allclose(ensemble(x), mean, atol=1e-7)
        assert torch.allclose(torch.sigmoid(ensemble.logits(x)), mean, atol=1e-6)
    fast = prepare_for_inference(ensemble, precision="float32")
    assert fast.precision == "float32" and len(fast.members) == 2
    assert torch.allclose(fast(x), mean, atol=1e-5)
    assert torch.allclose(torch.sigmoid(fast.logits(x)), mean, atol=1e-5)


def test_the_detector_runs_an_ensemble_as_its_mean_map(tmp_path):
    """The reddest-disc network and one that scores 0.5 everywhere: the ensemble offers
    the same pixel, at the mean of the two scores."""
    red = _save(tmp_path, "red.pt", make_red_threshold_model(6, gain=8.0))
    flat = _save(tmp_path, "flat.pt", make_red_threshold_model(6, gain=0.0))
    ensemble = tmp_path / "ensemble.pt"
    write_ensemble([red, flat], ensemble)
    rgb, depth, K, X_WC = _frame()
    best = {}
    for name, path in (("red", red), ("ensemble", ensemble)):
        detector = _detector(path, K, top_k=1, precision="float32")
        context = detector.CreateDefaultContext()
        _fix(detector, context, rgb, depth, X_WC)
        best[name] = detector.candidates_output_port().Eval(context)[0]
    assert best["ensemble"].pixel == best["red"].pixel
    assert best["ensemble"].score == pytest.approx((best["red"].score + 0.5) / 2, abs=2e-3)
    np.testing.assert_allclose(best["ensemble"].p_W, best["red"].p_W)


def test_unlike_or_bad_members_are_refused_in_one_line(two_networks, tmp_path, capsys):
    rgb = _save(tmp_path, "rgb.pt", SuctionUNet(3, 0.25), mode="rgb")
    wide = _save(tmp_path, "wide.pt", SuctionUNet(6, 0.5))
    box = tmp_path / "box.pt"
    save_weights(SuctionUNet(6, 0.25), box, mode="rgbpoints", meta={"points": "box"})
    ensemble = tmp_path / "ensemble.pt"
    write_ensemble(two_networks, ensemble)
    first = str(two_networks[0])
    cases = {
        "at least 2 weights files": [first],
        "first member's mode 'rgbpoints', got 'rgb'": [first, str(rgb)],
        "first member's width 0.25, got 0.5": [first, str(wide)],
        "meta.points: expected the first member's meta.points 'metric', got 'box'":
            [first, str(box)],
        "is an ensemble already": [first, str(ensemble)],
        "weights file not found": [first, str(tmp_path / "missing.pt")],
    }
    for expected, weights in cases.items():
        out = tmp_path / "new.pt"
        assert main([*weights, "--out", str(out)]) == 2
        error = capsys.readouterr().err
        assert expected in error and error.count("\n") == 1, error
        assert not out.exists()  # nothing half-written
    assert main([first, str(two_networks[1]), "--out", first]) == 2
    assert "would overwrite one of its members" in capsys.readouterr().err
    assert load_weights(first)[1] == "rgbpoints"  # the member is untouched


def test_a_damaged_member_inside_an_ensemble_file_names_it(two_networks, tmp_path):
    payload = {"members": [torch.load(p, weights_only=True) for p in two_networks],
               "mode": "rgbpoints", "in_channels": 6, "width": 0.25, "meta": {}}
    del payload["members"][1]["state_dict"]["conv1.0.weight"]
    path = tmp_path / "damaged.pt"
    torch.save(payload, path)
    with pytest.raises(ValueError, match=r"damaged.pt: members\[1\]: state_dict: .*1 missing"):
        load_weights(path)

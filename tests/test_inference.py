"""Tests for perception.inference: the batch-norm fold, channels-last and bf16 agreement."""


import numpy as np
import pytest
import torch
from torch import nn

import perception.inference as inference
from perception.bench_detector import (
    WORKSPACE_MAX_W,
    WORKSPACE_MIN_W,
    make_red_threshold_model,
    make_synthetic_scene,
)
from perception.encoding import MODES, encode, encode_mask
from perception.ensemble import SuctionUNetEnsemble
from perception.inference import (
    EnsembleInference,
    InferenceModel,
    bf16_supported,
    fold_batch_norm,
    prepare_for_inference,
    resolve_precision,
)
from perception.shipped import shipped_weights_path
from perception.unet import SuctionUNet, load_weights

WEIGHTS = shipped_weights_path("rgbpoints")
SHIPPED_MODES = ("rgbpoints", "rgbpoints_curvature")  # the two shipped files
needs_bf16 = pytest.mark.skipif(not bf16_supported(), reason="CPU has no bf16 support")


@pytest.fixture(scope="module")
def shipped_file():
    """The shipped weights as the station loads them: a seed ensemble."""
    model, _, _ = load_weights(WEIGHTS, mode="rgbpoints")
    return model


@pytest.fixture(scope="module")
def shipped(shipped_file) -> SuctionUNet:
    """One trained network: the shipped ensemble's first member."""
    return shipped_file.members[0]


@pytest.mark.parametrize("mode", SHIPPED_MODES)
def test_the_shipped_ensembles_run_as_the_mean_of_their_fast_members(mode, scenes):
    ensemble, _, meta = load_weights(shipped_weights_path(mode), mode=mode)
    assert isinstance(ensemble, SuctionUNetEnsemble) and len(ensemble.members) == 3
    assert meta["points"] == "metric"
    x = _encoded(scenes[:4], mode)
    fast = prepare_for_inference(ensemble, precision="float32")
    assert isinstance(fast, EnsembleInference)
    torch.testing.assert_close(fast(x), _eager(ensemble, x), rtol=1e-4, atol=2e-5)
    members = torch.stack([_eager(m, x) for m in ensemble.members])
    assert (members.amax(0) - members.amin(0)).max() > 1e-3  # the members differ


@pytest.fixture(scope="module")
def scenes() -> list[dict]:
    """Held-out-like synthetic scenes (discs on a floor, some with a tilted camera)."""
    rng = np.random.default_rng(123)
    return [make_synthetic_scene(rng, width=320, height=240, n_discs=int(rng.integers(2, 6)),
                                 tilt_rad=float(rng.uniform(0.0, 0.2))) for _ in range(24)]


def _encoded(scenes: list[dict], mode: str = "rgbpoints") -> torch.Tensor:
    xs = []
    for scene in scenes:
        x, _ = encode(scene["rgb"], scene["depth"], mode=mode, K=scene["K"],
                      X_WC=scene["X_WC"], workspace_min_W=WORKSPACE_MIN_W,
                      workspace_max_W=WORKSPACE_MAX_W)
        xs.append(x)
    return torch.from_numpy(np.stack(xs))


def _top1(prob: torch.Tensor) -> np.ndarray:
    """(N, 2) row, column of each map's best pixel."""
    flat = prob.reshape(len(prob), -1).argmax(dim=1).numpy()
    return np.stack(np.unravel_index(flat, prob.shape[-2:]), axis=1)


def _eager(model: SuctionUNet, x: torch.Tensor) -> torch.Tensor:
    with torch.inference_mode():
        return model(x)


def _random_bn_model(width: float = 0.25, seed: int = 0) -> SuctionUNet:
    """A random model whose batch norms are far from the identity (so a missing fold shows)."""
    torch.manual_seed(seed)
    model = SuctionUNet(6, width)
    for module in model.modules():
        if isinstance(module, nn.BatchNorm2d):
            n = module.num_features
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.2, 3.0)
            with torch.no_grad():
                module.weight.uniform_(0.5, 1.5)
                module.bias.uniform_(-0.3, 0.3)
            assert module.running_mean.shape == (n,)
    # And an input standardisation far from none, which the fast path must keep.
    model.set_input_statistics(torch.linspace(0.1, 0.6, 6), torch.linspace(0.05, 0.3, 6))
    return model.eval()


def test_fold_removes_batch_norm_and_matches_the_model():
    model = _random_bn_model()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    folded = fold_batch_norm(model)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in folded.modules())
    assert folded.conv1[0].bias is not None and folded.deconv1[0].bias is not None
    # A real fold: the conv weights changed (scaled by gamma / sqrt(var + eps)).
    assert not torch.allclose(folded.conv1[0].weight, model.conv1[0].weight)
    assert not torch.allclose(folded.deconv2[0].weight, model.deconv2[0].weight)
    for name, tensor in model.state_dict().items():  # the original is untouched
        assert torch.equal(tensor, before[name])
    assert any(isinstance(m, nn.BatchNorm2d) for m in model.modules())
    x = torch.rand(3, 6, 128, 128)
    with torch.inference_mode():
        torch.testing.assert_close(folded.logits(x), model.logits(x), rtol=1e-4, atol=1e-4)


def test_fold_of_a_training_mode_model_uses_running_statistics():
    model = _random_bn_model(seed=1).train()
    folded = fold_batch_norm(model)
    assert model.training and not folded.training
    x = torch.rand(2, 6, 128, 128)
    model.eval()
    torch.testing.assert_close(_eager(folded, x), _eager(model, x), rtol=1e-4, atol=1e-5)


def test_fast_float32_matches_shipped_weights(shipped, scenes):
    fast = prepare_for_inference(shipped, precision="float32")
    assert fast.precision == "float32" and isinstance(fast, InferenceModel)
    assert fast.model.conv2[0].weight.is_contiguous(memory_format=torch.channels_last)
    x = _encoded(scenes[:8])
    prob = fast(x)
    assert prob.dtype == torch.float32 and prob.shape == (8, 1, 64, 64)
    assert prob.is_contiguous()
    torch.testing.assert_close(prob, _eager(shipped, x), rtol=1e-4, atol=2e-5)
    torch.testing.assert_close(fast(x[:1]), prob[:1], rtol=1e-4, atol=2e-5)  # batch of one


@needs_bf16
def test_auto_resolves_to_bfloat16_where_supported(shipped):
    assert resolve_precision("auto") == "bfloat16"
    fast = prepare_for_inference(shipped)
    assert fast.precision == "bfloat16"
    seen: list[torch.dtype] = []
    handle = fast.model.conv4[0].register_forward_hook(lambda m, i, o: seen.append(o.dtype))
    try:
        out = fast(torch.rand(1, 6, 128, 128))
    finally:
        handle.remove()
    assert seen == [torch.bfloat16]  # the convs really run in bf16
    assert out.dtype == torch.float32
    assert fast.model.conv2[0].weight.dtype == torch.bfloat16
    assert fast.model.conv9.conv.weight.dtype == torch.float32  # the float32 head,
    torch.testing.assert_close(fast.model.conv9.conv.weight, shipped.conv9.weight,
                               rtol=0, atol=0)  # never rounded to bf16


def test_compare_precisions_reports_agreement(shipped, scenes):
    if not bf16_supported():
        pytest.skip("CPU has no bf16 support")
    x = _encoded(scenes[:6]).numpy()
    report = inference.compare_precisions(shipped, x)
    assert report["n"] == 6 and not report["bit_identical"]
    assert report["top1_within_2px"] == 1.0 and report["max_abs_prob_diff"] < 0.05


@needs_bf16
@pytest.mark.parametrize("mode", SHIPPED_MODES)
def test_bfloat16_agrees_with_float32_on_held_out_scenes(mode, scenes):
    """bf16 is not float32 bit for bit, but its top-1 pixel is float32's on every scene
    (within 2 px, or a peak float32 scores within 1e-3 of its best: a near tie), for the
    first member of each shipped file."""
    shipped = load_weights(shipped_weights_path(mode), mode=mode)[0].members[0]
    x = _encoded(scenes, mode)
    f32 = prepare_for_inference(shipped, precision="float32")(x)
    bf16 = prepare_for_inference(shipped, precision="bfloat16")(x)
    assert bf16.dtype == torch.float32 and bf16.shape == f32.shape
    assert not torch.equal(bf16, f32)  # a bf16 path that silently ran float32 fails here
    assert (bf16 - f32).abs().max() < 0.05
    assert (bf16 - f32).abs().mean() < 5e-3
    agrees = inference.top1_agrees(bf16[:, 0].numpy(), f32[:, 0].numpy())
    assert agrees.all()
    distance = np.abs(_top1(bf16) - _top1(f32)).max(axis=1)
    assert np.mean(distance <= 2) >= 0.9  # Ties are rare: most top-1 pixels do not move.
    # Not garbage: the maps (which vary across the scene) agree as a whole.
    corr = np.corrcoef(bf16.flatten().numpy(), f32.flatten().numpy())[0, 1]
    assert f32.std() > 0.05 and corr > 0.99


@needs_bf16
def test_bfloat16_random_weights_agree_on_logits(scenes):
    """Random weights, far-from-identity batch norms: bf16 logits follow float32's."""
    model = _random_bn_model(width=0.5, seed=4)
    x = _encoded(scenes[:12])
    f32 = prepare_for_inference(model, precision="float32").logits(x)
    bf16 = prepare_for_inference(model, precision="bfloat16").logits(x)
    with torch.inference_mode():
        torch.testing.assert_close(f32, model.logits(x), rtol=1e-4, atol=1e-4)
    assert bf16.dtype == torch.float32 and not torch.equal(bf16, f32)
    spread = float(f32.std())
    assert spread > 0 and float((bf16 - f32).abs().max()) < 0.15 * spread
    distance = np.abs(_top1(bf16) - _top1(f32)).max(axis=1)
    assert np.mean(distance <= 2) >= 0.9


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_known_answer_model_marks_the_discs(precision, scenes):
    """A hand-set net that marks red pixels: both precisions find the disc tops."""
    if precision == "bfloat16" and not bf16_supported():
        pytest.skip("CPU has no bf16 support")
    model = make_red_threshold_model(MODES["rgb"])
    fast = prepare_for_inference(model, precision=precision)
    for scene in scenes[:6]:
        x, crop = encode(scene["rgb"], scene["depth"], mode="rgb", K=scene["K"],
                         X_WC=scene["X_WC"], workspace_min_W=WORKSPACE_MIN_W,
                         workspace_max_W=WORKSPACE_MAX_W)
        prob = fast(torch.from_numpy(x)[None])[0, 0].numpy()
        discs = encode_mask((scene["label"] >= 0).astype(np.uint8), crop) > 0
        assert np.mean((prob > 0.5) == discs) > 0.95


def test_unsupported_cpu_falls_back_or_refuses(monkeypatch, shipped):
    monkeypatch.setattr(inference, "bf16_supported", lambda: False)
    assert resolve_precision("auto") == "float32"
    fast = prepare_for_inference(shipped, precision="auto")
    assert fast.precision == "float32"
    assert fast.model.conv1[0].weight.dtype == torch.float32
    with pytest.raises(ValueError, match="bfloat16"):
        prepare_for_inference(shipped, precision="bfloat16")


def test_bad_precision_and_input_raise(shipped):
    with pytest.raises(ValueError, match="precision"):
        prepare_for_inference(shipped, precision="float16")
    fast = prepare_for_inference(shipped, precision="float32")
    with pytest.raises(ValueError, match="expected"):
        fast(torch.rand(1, 3, 128, 128))
    assert "float32" in repr(fast)


def test_bf16_supported_is_a_bool():
    assert isinstance(bf16_supported(), bool)


def test_top1_agreement_allows_near_ties_but_not_worse_pixels():
    reference = np.zeros((3, 64, 64), np.float32)
    reference[:, 10, 10] = 0.9
    reference[:, 40, 40] = 0.9 - 5e-4  # a near tie, far away
    reference[:, 50, 5] = 0.8  # clearly worse
    fast = np.zeros_like(reference)
    fast[0, 11, 10] = 1.0  # 1 px off the best
    fast[1, 40, 40] = 1.0  # the tied peak
    fast[2, 50, 5] = 1.0  # the worse one
    assert inference.top1_agrees(fast, reference).tolist() == [True, True, False]

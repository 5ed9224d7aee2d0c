"""The SR300-like depth noise, as a function and as a LeafSystem on its own."""

import numpy as np
import pytest
from pydrake.geometry import RenderEngineVtkParams
from pydrake.systems.sensors import ImageDepth32F

from station.build import build_station
from station.camera import DepthNoise, DepthNoiseConfig, apply_depth_noise, render_engine_params
from station.scenario import load_scenario


def _flat(depth: float = 0.6, shape=(240, 320)) -> np.ndarray:
    return np.full(shape, depth, np.float32)


def test_no_return_becomes_zero():
    depth = _flat()
    depth[0, :10] = np.inf
    depth[1, :10] = np.nan
    depth[2, :10] = 0.0
    out = apply_depth_noise(depth, DepthNoiseConfig(enabled=False), np.random.default_rng(0))
    assert np.all(out[:3, :10] == 0) and np.all(out[3:] == pytest.approx(0.6))


def test_gaussian_noise_has_the_configured_spread():
    config = DepthNoiseConfig(dropout_fraction=0.0, edge_dropout=0.0)
    out = apply_depth_noise(_flat(0.6), config, np.random.default_rng(0))
    expected = config.stddev_m + config.stddev_quadratic * 0.6**2
    assert abs(out.mean() - 0.6) < 1e-4
    assert out.std() == pytest.approx(expected, rel=0.05)


def test_dropout_holes_cover_about_the_configured_fraction():
    config = DepthNoiseConfig(dropout_fraction=0.05, edge_dropout=0.0, stddev_m=0,
                              stddev_quadratic=0)
    out = apply_depth_noise(_flat(0.6, (480, 640)), config, np.random.default_rng(0))
    fraction = np.mean(out == 0)
    assert 0.03 < fraction < 0.06


def test_edges_lose_depth_and_out_of_range_is_zero():
    depth = _flat(0.6)
    depth[:, 160:] = 0.5  # A 10 cm step.
    depth[:5] = 1.8  # Beyond max_range_m.
    config = DepthNoiseConfig(dropout_fraction=0.0, edge_dropout=1.0, stddev_m=0,
                              stddev_quadratic=0)
    out = apply_depth_noise(depth, config, np.random.default_rng(0))
    assert np.all(out[5:, 160] == 0)
    assert np.all(out[:5] == 0)
    assert np.all(out[6:, :159] > 0)


def test_depth_noise_system_is_deterministic_in_seed_and_time():
    config = DepthNoiseConfig()
    system = DepthNoise(config, width=64, height=48, seed=3)
    context = system.CreateDefaultContext()
    image = ImageDepth32F(64, 48)
    image.mutable_data[:, :, 0] = 0.65
    system.depth_image_input_port().FixValue(context, image)
    first = system.depth_image_output_port().Eval(context).data.copy()
    again = DepthNoise(config, width=64, height=48, seed=3)
    context2 = again.CreateDefaultContext()
    again.depth_image_input_port().FixValue(context2, image)
    np.testing.assert_array_equal(first, again.depth_image_output_port().Eval(context2).data)
    context.SetTime(0.1)
    later = system.depth_image_output_port().Eval(context).data
    assert not np.array_equal(first, later)
    assert abs(float(np.median(first[first > 0])) - 0.65) < 0.005


def _mean_rgb(scenario) -> float:
    station = build_station(scenario)
    context = station.CreateDefaultContext()
    return float(station.GetOutputPort("camera.rgb_image").Eval(context).data[:, :, :3].mean())


def test_the_camera_renders_with_the_scenarios_render_engine_settings(write_scenario):
    text = ("clutter:\n  count: 0\ncamera:\n  config:\n    renderer_class: !RenderEngineVtkParams\n"
            "      lights:\n        - type: directional\n          direction: [0, 0, 1]\n"
            "          intensity: 0.15\n")
    dim = load_scenario(write_scenario(text))
    assert isinstance(dim.camera.config.renderer_class, RenderEngineVtkParams)
    default = load_scenario(write_scenario("clutter:\n  count: 0\n", name="default.yaml"))
    assert _mean_rgb(dim) < 0.6 * _mean_rgb(default)  # One dim light instead of the default.
    with pytest.raises(ValueError, match="RenderEngineVtk"):
        default.camera.config.renderer_class = "RenderEngineGl"
        render_engine_params(default.camera.config)

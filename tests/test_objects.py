"""Generated bins and cylinders: correct mass properties, non-overlapping release poses."""

import numpy as np
import pytest
import trimesh
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, MultibodyPlant
from pydrake.systems.framework import DiagramBuilder

from station.bins import BinConfig
from station.objects import (
    ClutterConfig,
    CylinderSpec,
    bin_sdf,
    cylinder_sdf,
    sample_cylinders,
    sample_drop_poses,
)


def test_cylinder_inertia_matches_trimesh():
    spec = CylinderSpec(name="c", radius=0.03, length=0.1, mass=0.12, rgba=(1, 0, 0, 1))
    mesh = trimesh.creation.cylinder(radius=spec.radius, height=spec.length, sections=256)
    mesh.density = spec.mass / mesh.volume
    expected = np.diag(mesh.moment_inertia)
    np.testing.assert_allclose(spec.inertia_diagonal(), expected, rtol=2e-3)


def test_cylinder_sdf_parses_with_mass_and_inertia():
    spec = CylinderSpec(name="cyl", radius=0.025, length=0.08, mass=0.05, rgba=(0, 1, 0, 1))
    plant = MultibodyPlant(0.001)
    Parser(plant).AddModelsFromString(cylinder_sdf(spec, friction=0.5), "sdf")
    plant.Finalize()
    body = plant.GetBodyByName("cyl")
    assert body.default_mass() == spec.mass
    inertia = body.default_rotational_inertia().CopyToFullMatrix3()
    np.testing.assert_allclose(np.diag(inertia), spec.inertia_diagonal(), rtol=1e-9)


def test_bin_sdf_has_floor_and_four_walls():
    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlantSceneGraph(builder, 0.001)
    Parser(plant).AddModelsFromString(bin_sdf("tote", BinConfig()), "sdf")
    plant.Finalize()
    body = plant.GetBodyByName("tote_body")
    assert len(plant.GetCollisionGeometriesForBody(body)) == 5


def test_sampled_cylinders_respect_ranges():
    config = ClutterConfig(count=50)
    specs = sample_cylinders(config, np.random.default_rng(0))
    assert len(specs) == 50
    assert len({s.name for s in specs}) == 50
    for s in specs:
        assert config.radius_range[0] <= s.radius <= config.radius_range[1]
        assert config.length_range[0] <= s.length <= config.length_range[1]
        assert config.mass_range[0] <= s.mass <= config.mass_range[1]


def test_sampling_is_deterministic_per_seed():
    a = sample_cylinders(ClutterConfig(), np.random.default_rng(5))
    b = sample_cylinders(ClutterConfig(), np.random.default_rng(5))
    c = sample_cylinders(ClutterConfig(), np.random.default_rng(6))
    assert a == b and a != c


def test_drop_poses_do_not_overlap_and_lie_over_the_tote():
    tote = BinConfig()
    rng = np.random.default_rng(1)
    specs = sample_cylinders(ClutterConfig(count=20), rng)
    poses = sample_drop_poses(specs, tote=tote, drop_height=0.05, rng=rng)
    centres = np.array([X.translation() for X in poses])
    radii = np.array([s.bounding_radius() for s in specs])
    for i in range(len(specs)):
        for j in range(i):
            assert np.linalg.norm(centres[i] - centres[j]) > radii[i] + radii[j]
    p_T = centres - tote.pose.GetDeterministicValue().translation()
    # Bounding spheres inside the walls and above the floor.
    assert np.all(np.abs(p_T[:, 0]) + radii <= tote.inner_size[0] / 2)
    assert np.all(np.abs(p_T[:, 1]) + radii <= tote.inner_size[1] / 2)
    assert np.all(p_T[:, 2] - radii >= tote.floor_thickness)


def test_family_mix_splits_the_count_by_share_and_reports_each_family():
    from station.objects import FamilyConfig, family_counts, sample_objects

    config = ClutterConfig(count=7, families=[
        FamilyConfig(family="box", share=2.0), FamilyConfig(family="sphere", share=1.0),
        FamilyConfig(family="capsule", share=1.0, radius_range=[0.015, 0.02])])
    assert family_counts(config) == [3, 2, 2]  # 3.5, 1.75, 1.75 by largest remainder
    specs = sample_objects(config, np.random.default_rng(3))
    assert sorted(s.family for s in specs) == ["box"] * 3 + ["capsule"] * 2 + ["sphere"] * 2
    again = sample_objects(config, np.random.default_rng(3))
    assert [s.name for s in specs] == [s.name for s in again]  # Deterministic per seed.
    for spec in specs:
        assert 0.020 <= spec.mass <= 0.150 and spec.size()


def test_density_sets_the_mass_from_the_volume():
    from station.objects import FamilyConfig, sample_objects

    config = ClutterConfig(count=3, families=[FamilyConfig(
        family="box", size_range=[0.05, 0.05], density_range=[400.0, 400.0])])
    for spec in sample_objects(config, np.random.default_rng(0)):
        assert spec.mass == pytest.approx(400.0 * 0.05**3)


def test_a_clutter_larger_than_the_tote_is_a_scenario_error():
    from station.checks import ConfigProblem
    from station.objects import check_clutter_config

    check_clutter_config(ClutterConfig(count=10), tote=BinConfig())
    with pytest.raises(ConfigProblem, match="fits in the tote") as error:
        check_clutter_config(ClutterConfig(count=20), tote=BinConfig())
    assert error.value.key == "count"
    with pytest.raises(ConfigProblem, match="0..200"):
        check_clutter_config(ClutterConfig(count=100000), tote=BinConfig())

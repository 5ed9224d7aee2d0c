"""The drop bin is compliant, so a delivered object lands and stays (station.rebound)."""

import pytest
from pydrake.geometry import Role
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.systems.framework import DiagramBuilder

from station.objects import CylinderSpec, bin_sdf
from station.rebound import drop, main
from station.scenario import Scenario

# The 59 g cylinder that household seed 19 flung out of a rigid drop bin.
_CYLINDER = CylinderSpec("cylinder", 0.0277, 0.089, 0.059, (0.8, 0.2, 0.2, 1.0))


def _moduli(config) -> set[float | None]:
    """The hydroelastic modulus of each of a bin's collision boxes (None: rigid)."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.004)
    Parser(plant).AddModelsFromString(bin_sdf("bin", config), "sdf")
    plant.Finalize()
    inspector = scene_graph.model_inspector()
    moduli = set()
    for geometry_id in plant.GetCollisionGeometriesForBody(plant.GetBodyByName("bin_body")):
        props = inspector.GetProperties(geometry_id, Role.kProximity)
        moduli.add(props.GetPropertyOrDefault("hydroelastic", "hydroelastic_modulus", None))
    return moduli


def test_the_drop_bin_is_compliant_and_the_tote_rigid() -> None:
    scenario = Scenario()
    assert scenario.drop_bin.compliant_modulus == pytest.approx(5e6)
    assert scenario.bin.compliant_modulus is None
    assert _moduli(scenario.drop_bin) == {5e6}  # floor and walls
    assert _moduli(scenario.bin) == {None}


@pytest.mark.parametrize("height_m", [0.1, 0.2, 0.3])
def test_a_cylinder_dropped_in_the_drop_bin_loses_its_energy(height_m: float) -> None:
    """Dropped from 10-30 cm (1.4-2.5 m/s) at tilts of 0-20°, it keeps at most a tenth of
    its energy (on a rigid floor a third of such drops gained energy, up to 70 times)."""
    for tilt_deg in (0.0, 5.0, 10.0, 15.0, 20.0):
        result = drop(_CYLINDER, height_m=height_m, tilt_deg=tilt_deg, scenario=Scenario())
        assert result.impact_speed > 1.3
        assert result.energy_ratio < 0.1, (height_m, tilt_deg, result)


def test_the_command_prints_a_table(capsys) -> None:
    assert main(["--heights", "0.1", "--tilts", "0"]) == 0
    out = capsys.readouterr().out
    assert "compliant, 5e+06 Pa" in out
    assert "| 0.10 | 0 |" in out


@pytest.mark.parametrize("args, words", [
    (["--heights", "0"], "positive"), (["--tilts", "95"], "[0, 90)"),
    (["--time-step", "-0.004"], "positive"), (["missing.yaml"], "missing.yaml")])
def test_bad_arguments_are_one_line_errors(args, words, capsys) -> None:
    try:
        status = main(args)
    except SystemExit as exit_:  # argparse's own usage error
        status = exit_.code
    assert status == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert words in err[-1] and "Traceback" not in "".join(err)

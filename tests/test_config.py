"""Malformed configs are rejected with a message naming the file, the field and the fix."""

import re

import numpy as np
import pytest

import jaxbrace as jb
from jaxbrace._config import DEFAULT_BRACE, DEFAULT_CONTROLLER, DEFAULT_SCENARIO, DEFAULT_SENSORS, DEFAULT_TORSO

BRACE_TEXT = DEFAULT_BRACE.read_text()
TORSO_TEXT = DEFAULT_TORSO.read_text()
SCENARIO_TEXT = DEFAULT_SCENARIO.read_text()

B3_PRINTED = """b3 = [
  [176.061, 179.597, 156.992, -180.513, -213.135, -208.14],
  [411.752, 429.23, 454.616, 453.789, 428.366, 410.858],
  [112.624, 79.261, -231.057, -236.103, 74.284, 107.311],
]"""
A3_PRINTED = """a3 = [
  [41.964, 239.494, 228.633, -254.861, -269.628, -83.916],
  [299.536, 334.648, 330.442, 322.564, 326.351, 297.72],
  [168.756, -56.623, -111.194, -124.31, -70.448, 166.489],
]"""


def _sub(text, old, new):
    assert old in text, old
    return text.replace(old, new, 1)


# (name, edit of the brace file, field expected in the message, words expected in the message)
BRACE_CASES = [
    ("unknown key", lambda t: _sub(t, "[rings]\n", "[rings]\ncolour = 3\n"), "[rings].colour", "unknown key"),
    ("unknown section", lambda t: t + "\n[extras]\nx = 1\n", "[extras]", "unknown section"),
    ("wrong shape", lambda t: _sub(t, "[22.549, 246.631, 244.36, -273.2, -271.249, -55.177]",
                                   "[22.549, 246.631, 244.36, -273.2, -271.249]"), "[geometry].a1", "shape"),
    ("negative ring mass", lambda t: _sub(t, "mass_kg = [2.128", "mass_kg = [-2.128"), "[rings].mass_kg", "> 0"),
    ("zero piston mass", lambda t: _sub(t, "piston_mass_kg = [\n  [0.0024", "piston_mass_kg = [\n  [0.0"),
     "[limbs].piston_mass_kg", "> 0"),
    ("nan inertia", lambda t: _sub(t, "[0.0597, 0.0487, 0.0612]", "[nan, 0.0487, 0.0612]"),
     "[rings].inertia_diag_kg_m2", "NaN"),
    ("infinite gravity", lambda t: _sub(t, "[0.0, -9.81, 0.0]", "[0.0, -inf, 0.0]"),
     "[environment].gravity_m_s2", "infinity"),
    ("non-physical inertia", lambda t: _sub(t, "[0.0597, 0.0487, 0.0612]", "[0.0597, 0.0487, 0.5]"),
     "[rings].inertia_diag_kg_m2", "triangle"),
    ("unequal transverse inertia", lambda t: _sub(t, "[8.75e-8, 1.16087e-5, 1.16087e-5]",
                                                  "[5.0e-6, 1.16087e-5, 1.3e-5]"),
     "[limbs].cylinder_inertia_diag_kg_m2", "transverse"),
    ("missing field", lambda t: re.sub(r"cylinder_com_mm = \[.*?\n\]\n", "", t, flags=re.S),
     "[limbs].cylinder_com_mm", "missing"),
    ("bad units", lambda t: _sub(t, 'units = "mm"', 'units = "inch"'), "[geometry].units", "expected one of"),
    ("zero-length leg", lambda t: _sub(t, A3_PRINTED, A3_PRINTED.replace("a3 =", "a3 =").replace(
        "[41.964, 239.494", "[176.061, 239.494").replace("[299.536,", "[411.752,").replace(
        "[168.756,", "[112.624,")), "[geometry].a3/b3", "leg 1 has length"),
    ("collinear joints", lambda t: _sub(t, B3_PRINTED, """b3 = [
  [0.0, 10.0, 20.0, 30.0, 40.0, 50.0],
  [411.752, 411.752, 411.752, 411.752, 411.752, 411.752],
  [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
]"""), "[geometry].b3", "collinear"),
    ("parallel legs (singular platform)", lambda t: _sub(t, B3_PRINTED, """b3 = [
  [41.964, 239.494, 228.633, -254.861, -269.628, -83.916],
  [479.536, 514.648, 510.442, 502.564, 506.351, 477.72],
  [168.756, -56.623, -111.194, -124.31, -70.448, 166.489],
]"""), "[geometry].a3/b3", "condition number"),
    ("stroke longer than a leg", lambda t: _sub(t, "stroke_mm = 50.0", "stroke_mm = 500.0"),
     "[actuators].stroke_mm", "zero-length"),
    ("text where numbers belong", lambda t: _sub(t, "max_force_n = 500.0", 'max_force_n = "lots"'),
     "[actuators].max_force_n", "expected numbers"),
    ("not TOML", lambda t: t + "\nthis is = = not toml\n", "", "not valid TOML"),
]



TORSO_CASES = [
    ("negative stiffness", lambda t: _sub(t, "[2758.34, 2758.34, 2758.34, 31.03", "[-2758.34, 2758.34, 2758.34, 31.03"),
     "[torso].stiffness", ">= 0"),
    ("wrong shape", lambda t: _sub(t, "  [0.5, 0.5, 0.5, 0.005625, 0.01125, 0.005625],\n", ""), "[torso].mass", "shape"),
    ("unknown key", lambda t: t + "\nstiffnes = 1.0\n", "[torso].stiffnes", "unknown key"),
]



SCENARIO_CASES = [
    ("negative dt", lambda t: _sub(t, "dt_s = 0.001", "dt_s = -0.001"), "[simulation].dt_s", "> 0"),
    ("fractional step count", lambda t: _sub(t, "duration_s = 4.0", "duration_s = 4.0005"),
     "[simulation].duration_s", "whole number"),
    ("unknown integrator", lambda t: _sub(t, 'integrator = "semi_implicit_euler"', 'integrator = "leapfrog"'),
     "[simulation].integrator", "expected one of"),
    ("move longer than the run", lambda t: _sub(t, "move_duration_s = 2.0", "move_duration_s = 9.0"),
     "[trajectory].move_duration_s", "exceeds"),
]



CONTROLLER_TEXT = DEFAULT_CONTROLLER.read_text()
CONTROLLER_CASES = [
    ("forgetting above one", lambda t: _sub(t, "forgetting = 0.999", "forgetting = 1.5"), "[rls].forgetting", "<= 1"),
    ("zero desired mass", lambda t: _sub(t, "mass_kg = [50.0, 50.0, 50.0]", "mass_kg = [0.0, 50.0, 50.0]"),
     "[impedance].mass_kg", "> 0"),
    ("unknown section", lambda t: t + "\n[fic]\ngain = 1\n", "[fic]", "unknown section"),
]

SENSORS_TEXT = DEFAULT_SENSORS.read_text()
SENSORS_CASES = [
    ("negative noise", lambda t: _sub(t, "noise_std = [0.0,", "noise_std = [-1.0,"), "[wrench].noise_std", ">= 0"),
    ("wrong shape", lambda t: _sub(t, "bias = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]", "bias = [0.0, 0.0]"),
     "[wrench].bias", "shape"),
    ("fractional latency", lambda t: _sub(t, "latency_periods = 0 ", "latency_periods = 1.5 "),
     "[wrench].latency_periods", "whole number"),
    ("certain dropout", lambda t: _sub(t, "dropout_probability = 0.0", "dropout_probability = 1.0"),
     "[wrench].dropout_probability", "< 1"),
    ("pose model with exact state", lambda t: _sub(t, "[velocity]            #", "[velocity]\nnoise_std = [1e-4, 0, 0, 0, 0, 0]\n#"),
     "[velocity].noise_std", "exact_state = false"),
    ("unknown key", lambda t: _sub(t, "[wrench]  ", "[wrench]\ngain = 2.0\n  "), "[wrench].gain", "unknown key"),
    ("bad seed", lambda t: _sub(t, "seed = 0 ", "seed = 0.5 "), "[sensors].seed", "integer"),
]

# (loader, default text, case) for every malformed file
ALL_CASES = (
    [(jb.load_config, BRACE_TEXT, c) for c in BRACE_CASES]
    + [(jb.load_torso, TORSO_TEXT, c) for c in TORSO_CASES]
    + [(jb.load_scenario_dict, SCENARIO_TEXT, c) for c in SCENARIO_CASES]
    + [(jb.load_controller, CONTROLLER_TEXT, c) for c in CONTROLLER_CASES]
    + [(jb.load_sensors, SENSORS_TEXT, c) for c in SENSORS_CASES]
)


@pytest.mark.parametrize("loader, text, case", ALL_CASES,
                         ids=[f"{ld.__name__}: {c[0]}" for ld, _, c in ALL_CASES])
def test_malformed_configs_are_rejected(loader, text, case, tmp_path):
    _, edit, field, words = case
    path = tmp_path / "config.toml"
    path.write_text(edit(text))
    with pytest.raises(jb.ConfigError) as err:
        loader(path)
    message = str(err.value)
    assert str(path) in message, message
    assert field in message, message
    assert words in message, message


def test_missing_file_is_named(tmp_path):
    path = tmp_path / "nowhere.toml"
    with pytest.raises(jb.ConfigError, match="file not found"):
        jb.load_config(path)


def test_default_configs_load():
    brace = jb.load_config()
    assert brace.ring_mass.shape == (3,) and brace.home_lengths.shape == (18,)
    torso = jb.load_torso()
    assert float(torso.stiffness[0, 0]) == 2758.34
    _, _, scenario = jb.load_scenario_dict()
    assert scenario["n_steps"] == 4000


def _geometry_in_metres(text):
    """The brace file with its joint coordinates (the [geometry] arrays) in metres."""
    head, rest = text.split("[geometry]", 1)
    geometry, tail = rest.split("\n[", 1)
    lines = []
    for line in geometry.split("\n"):
        code, hash_, comment = line.partition("#")
        code = re.sub(r"(?<![\w.])-?\d+\.?\d*(?:e-?\d+)?", lambda m: repr(float(m.group()) * 1e-3), code)
        lines.append(code + hash_ + comment)
    geometry = "\n".join(lines).replace('units = "mm"', 'units = "m"')
    return head + "[geometry]" + geometry + "\n[" + tail


def test_units_m_scales_the_coordinates_only(tmp_path):
    """`units` is the unit of the joint coordinates; *_mm keys stay mm (an all-SI file loads)."""
    path = tmp_path / "brace.toml"
    path.write_text(_geometry_in_metres(BRACE_TEXT))
    si, default = jb.load_config(path), jb.load_config()
    for a, b in zip(si, default):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-15)


def test_mm_coordinates_declared_as_metres_are_rejected(tmp_path):
    path = tmp_path / "brace.toml"
    path.write_text(_sub(BRACE_TEXT, 'units = "mm"', 'units = "m"'))
    with pytest.raises(jb.ConfigError, match=r"\[geometry\].a1/b1: leg 1 .*check `units`"):
        jb.load_config(path)


def test_boolean_is_not_read_as_a_number(tmp_path):
    path = tmp_path / "torso.toml"
    path.write_text(_sub(TORSO_TEXT, "[0.5, 0.5, 0.5, 0.005625", "[true, 0.5, 0.5, 0.005625"))
    with pytest.raises(jb.ConfigError, match=r"\[torso\].mass: expected numbers, got a boolean"):
        jb.load_torso(path)


def test_torso_stiffness_in_n_per_mm_warns(tmp_path):
    path = tmp_path / "torso.toml"
    path.write_text(TORSO_TEXT.replace("[2758.34, 2758.34, 2758.34,", "[2.75834, 2.75834, 2.75834,"))
    with pytest.warns(jb.ConfigWarning, match=r"\[torso\].stiffness: 2.75834 N/m is outside"):
        jb.load_torso(path)


@pytest.mark.parametrize("edit, field, words", [
    (lambda t: _sub(t, "dt_s = 0.001", "dt_s = 1e-9"), "[simulation].dt_s", "below"),
    (lambda t: _sub(t, "duration_s = 4.0", "duration_s = 1e6"), "[simulation].duration_s", "memory"),
    (lambda t: t.replace("[-12.0, 0.0, 0.0, 0.0, 0.0, 0.0]", "[-120.0, 0.0, 0.0, 0.0, 0.0, 0.0]"),
     "[trajectory].displacement_mm", "workspace"),
])
def test_scenario_beyond_what_the_brace_or_memory_allows_is_rejected(edit, field, words, tmp_path):
    path = tmp_path / "scenario.toml"
    path.write_text(edit(SCENARIO_TEXT))
    with pytest.raises(jb.ConfigError, match=re.escape(field) + ".*" + words):
        jb.load_scenario_dict(path)


def test_a_move_in_metres_written_as_mm_warns(tmp_path):
    path = tmp_path / "scenario.toml"
    path.write_text(SCENARIO_TEXT.replace("[-12.0, 0.0, 0.0,", "[-0.012, 0.0, 0.0,"))
    with pytest.warns(jb.ConfigWarning, match="metres written in a mm field"):
        jb.load_scenario_dict(path)


def test_modelled_state_sensors_load(tmp_path):
    path = tmp_path / "sensors.toml"
    path.write_text(SENSORS_TEXT.replace("exact_state = true", "exact_state = false").replace(
        "[pose]                #", "[pose]\nnoise_std = [[1e-4, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0]]\n"
        "latency_periods = 2\ncutoff_hz = 50.0\n#"))
    s = jb.load_sensors(path, dt=1e-3)
    assert s.layout == jb.SensorLayout(latency=(2, 0, 0), exact_state=False)
    assert float(s.params.pose.noise_std[0]) == 1e-4 and float(s.params.pose.noise_std[6]) == 0.0
    assert 0 < float(s.params.pose.filter_alpha) < 1 and float(s.params.wrench.filter_alpha) == 1.0

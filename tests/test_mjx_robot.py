"""A robot of one's own on the MJX backend (``SimConfig(backend="mjx", mjcf=FILE)``,
``--mjcf FILE``): the MJCF contract of :mod:`jaxslide.model.mjx_backend`, its errors, and a
rearranged but physically equal Qolo giving Qolo's results."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslide.cli import main
from jaxslide.config import load_run_config
from jaxslide.model import mjx_backend
from jaxslide.model.mujoco_c import MujocoPlant
from jaxslide.model.params import PlantParams
from jaxslide.simulate import SimConfig, SimParams, simulate
from jaxslide.tune.sensitivity import as_float64
from tests.conftest import head_on_scenarios

# The module-scoped fixtures are built once per worker: this file's tests stay on one xdist
# worker so that they are built once (make test runs --dist loadgroup).
pytestmark = pytest.mark.xdist_group("test_mjx_robot")

pytest.importorskip("mujoco")

QOLO_XML = mjx_backend.qolo_robot_mjcf()
#: The rearranged Qolo against the generated one on the same impact: peak contact force and
#: peak sensor force (relative), the mean force of the last 0.25 s [N]. The only physical difference is the caster's 0.5 kg at 0.3 m behind
#: the axle: 0.045 kg·m² more yaw inertia (1.1 %).
PEAK_RTOL = 0.01
MEAN_FORCE_ATOL = 0.5
#: MJX against MuJoCo C on the rearranged robot, float64 [m, rad, m/s, rad/s].
C_STATE_ATOL = 1e-9


def rearranged_qolo() -> str:
    """Qolo as a user might write it: the bumper inside an intermediate ``frame`` body (still at
    (l, 0) from the axle), a 10 kg seat, a free caster wheel on a hinge, its own sensors."""
    xml = QOLO_XML.replace(
        f'<body name="bumper" pos="{PlantParams().geometry.offset!r} 0 0">',
        '<body name="frame" pos="0.1 0 0.2">\n'
        '        <inertial pos="0 0 0" mass="1e-6" diaginertia="1e-9 1e-9 1e-9"/>\n'
        f'        <body name="bumper" pos="{PlantParams().geometry.offset - 0.1!r} 0 -0.2">')
    xml = xml.replace("      </body>\n    </body>\n  </worldbody>", """      </body>
      </body>
      <body name="seat" pos="0 0 0.6">
        <inertial pos="0 0 0" mass="10" diaginertia="1e-3 1e-3 1e-3"/>
      </body>
      <body name="caster" pos="-0.3 0 0.1">
        <joint name="caster_spin" type="hinge" axis="0 1 0"/>
        <inertial pos="0 0 0" mass="0.5" diaginertia="1e-3 1e-3 1e-3"/>
      </body>
    </body>
  </worldbody>
  <sensor>
    <torque name="ft_torque" site="ft_sensor"/>
    <force name="ft_force" site="ft_sensor"/>
    <jointvel name="caster_rate" joint="caster_spin"/>
  </sensor>""")
    assert "seat" in xml and "frame" in xml
    return xml


@pytest.fixture(scope="module")
def robot_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("robot") / "my_qolo.xml"
    path.write_text(rearranged_qolo())
    return path


def test_the_generated_qolo_layout():
    lay = mjx_backend.robot_layout(mjx_backend.QOLO)
    assert lay.base_qpos == (0, 1, 2) and lay.mount_qpos == (3, 4, 5)
    assert (lay.force_adr, lay.torque_adr) == (0, 3)
    assert lay.other_mass == 0.0 and lay.robot_nbody == 3
    np.testing.assert_allclose(lay.bumper_position, [PlantParams().geometry.offset, 0, 0])


def test_a_rearranged_qolo_is_located_by_name(robot_file):
    lay = mjx_backend.robot_layout(mjx_backend.read_robot(robot_file))
    assert lay.base_qpos == (0, 1, 2) and lay.mount_qpos == (3, 4, 5)
    # The user's sensors come in their order: the torque first, then the force.
    assert (lay.torque_adr, lay.force_adr) == (0, 3)
    np.testing.assert_allclose(lay.other_mass, 10.5 + 1e-6)
    np.testing.assert_allclose(lay.bumper_position[:2], [PlantParams().geometry.offset, 0],
                               atol=1e-12)


def test_a_rearranged_qolo_collides_like_the_generated_one(robot_file):
    """The same 1.25 m/s impact (wheel command held at 1.25 m/s) on the C engine for both files
    (MJX equals C on each: the next test and tests/test_mjx_backend.py)."""
    one = jax.tree_util.tree_map(lambda x: x[0], head_on_scenarios([1.25], approach_time=0.2))
    runs = {}
    for name, robot in (("own", mjx_backend.read_robot(robot_file)), ("qolo", mjx_backend.QOLO)):
        c = MujocoPlant(PlantParams(), one, 1.25e-3, robot)
        force, sensor = [], []
        for _ in range(800):  # 1 s: contact at 0.3 s, the peak, the push
            c.step(np.array([1.25, 0.0]))
            force.append(float(np.asarray(c.observe(np.zeros(6)).ped_force).sum()))
            sensor.append(np.linalg.norm(c.sensor[:2]))
        runs[name] = np.array(force), np.array(sensor)
    (own_f, own_s), (qolo_f, qolo_s) = runs["own"], runs["qolo"]
    assert qolo_f.max() > 200.0  # a real impact
    np.testing.assert_allclose(own_f.max(), qolo_f.max(), rtol=PEAK_RTOL)
    np.testing.assert_allclose(own_s.max(), qolo_s.max(), rtol=PEAK_RTOL)
    np.testing.assert_allclose(own_f[-200:].mean(), qolo_f[-200:].mean(), atol=MEAN_FORCE_ATOL)


@pytest.mark.slow
def test_mujoco_c_steps_a_rearranged_robot_like_mjx(robot_file):
    robot = mjx_backend.read_robot(robot_file)
    dt, steps = 1.25e-3, 400  # contact at 0.3 s
    with jax.enable_x64(True):
        plant = as_float64(PlantParams())
        one = jax.tree_util.tree_map(lambda x: x[0],
                                     as_float64(head_on_scenarios([1.0], approach_time=0.05)))
        c = MujocoPlant(plant, one, dt, robot)
        expected, peak = [], 0.0
        for _ in range(steps):
            c.step(np.array([1.0, 0.2]))
            expected.append(np.concatenate([c.data.qpos, c.data.qvel]))
            peak = max(peak, np.abs(c.sensor).max())

        def body(state, _):
            state = mjx_backend.step(plant, one, state, jnp.array([1.0, 0.2]), dt, robot)
            return state, jnp.concatenate([state.data.qpos, state.data.qvel])

        _, got = jax.jit(lambda s: jax.lax.scan(body, s, None, length=steps))(
            mjx_backend.init(plant, one, robot))
    np.testing.assert_allclose(np.asarray(got), np.array(expected), rtol=0, atol=C_STATE_ATOL)
    assert peak > 50.0  # it hit the pedestrian


BROKEN = {
    "no base_yaw": (lambda x: x.replace('<joint name="base_yaw" type="hinge" axis="0 0 1"/>', ""),
                    "joint 'base_yaw' is missing"),
    "base joints out of order": (
        lambda x: x.replace('<joint name="base_x" type="slide" axis="1 0 0"/>\n', "").replace(
            '<joint name="base_yaw" type="hinge" axis="0 0 1"/>',
            '<joint name="base_yaw" type="hinge" axis="0 0 1"/>\n'
            '      <joint name="base_x" type="slide" axis="1 0 0"/>'),
        "must come in that order"),
    "base_y a hinge": (
        lambda x: x.replace('name="base_y" type="slide"', 'name="base_y" type="hinge"'),
        "joint 'base_y' must be a slide with axis 0 1 0"),
    "half a mount": (lambda x: x.replace('<joint name="bumper_y"', '<joint name="bumper_w"'),
                     "joint 'bumper_y' is missing"),
    "a limp mount": (lambda x: x.replace(f'stiffness="{mjx_backend.MOUNT_STIFFNESS!r}"',
                                         'stiffness="0"'), "need a stiffness > 0"),
    "no bumper": (lambda x: x.replace('name="bumper"', 'name="shell"'), "body 'bumper' is missing"),
    "sensor axes": (lambda x: x.replace('xyaxes="0 -1 0 -1 0 0"', ""),
                    "must have the axes of frame S"),
    "no site": (lambda x: x.replace('<site name="ft_sensor"', '<site name="imu"'),
                "site 'ft_sensor' is missing"),
    "a pedestrian of its own": (
        lambda x: x.replace("  </worldbody>", '    <body name="pedestrian_0"/>\n  </worldbody>'),
        "is jaxslide's"),
    "not XML": (lambda x: x[:40], "not a valid MJCF"),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_a_broken_robot_file_is_named_with_what_is_wrong(case, tmp_path):
    edit, message = BROKEN[case]
    path = tmp_path / "robot.xml"
    broken = edit(QOLO_XML)
    assert broken != QOLO_XML
    path.write_text(broken)
    with pytest.raises(mjx_backend.RobotModelError, match=message) as e:
        SimConfig(backend="mjx", mjcf=str(path))
    assert str(path) in str(e.value)


def test_a_bumper_away_from_the_plants_geometry_is_an_error_before_tracing(tmp_path):
    path = tmp_path / "robot.xml"
    path.write_text(QOLO_XML.replace(f'pos="{PlantParams().geometry.offset!r} 0 0"',
                                     'pos="0.3 0 0"'))
    config = SimConfig(horizon=0.1, backend="mjx", mjcf=str(path))  # the file itself is fine
    with pytest.raises(mjx_backend.RobotModelError, match=r"x = 0\.3000.*geometry.offset"):
        simulate(SimParams(), head_on_scenarios([1.0]), config)


def test_mjcf_needs_the_mjx_backend_and_a_readable_file(tmp_path):
    with pytest.raises(ValueError, match="needs backend = 'mjx'"):
        SimConfig(backend="planar", mjcf=str(tmp_path / "robot.xml"))
    with pytest.raises(mjx_backend.RobotModelError, match="cannot read it"):
        SimConfig(backend="mjx", mjcf=str(tmp_path / "missing.xml"))


def test_a_config_names_its_robot_relative_to_its_folder(robot_file):
    config = robot_file.parent / "run.toml"
    config.write_text(f'[simulation]\nbackend = "mjx"\nmjcf = "{robot_file.name}"\n')
    assert load_run_config(config).sim.mjcf == str(robot_file.resolve())
    config.write_text('[simulation]\nbackend = "mjx"\nmjcf = 3\n')
    with pytest.raises(ValueError, match="simulation.mjcf: expected a path"):
        load_run_config(config)


def test_the_command_line_reports_a_broken_robot_before_simulating(tmp_path, capsys):
    path = tmp_path / "robot.xml"
    path.write_text(BROKEN["no site"][0](QOLO_XML))
    out = tmp_path / "run"
    assert main(["simulate", "--config", "configs/default.toml", "--mjcf", str(path),
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "site 'ft_sensor' is missing" in err and str(path) in err
    assert not (out / "metrics.json").exists()


@pytest.mark.slow
def test_the_command_line_simulates_a_robot_file_and_records_it(robot_file, tmp_path, capsys):
    """``jaxslide simulate --mjcf FILE`` runs on the file, and the run folder's config.json names
    it (so that ``jaxslide render`` re-simulates the same robot)."""
    config = tmp_path / "tiny.toml"
    config.write_text("[scenarios]\ncount = 2\nseed = 0\n[simulation]\nhorizon = 0.1\n")
    out = tmp_path / "run"
    assert main(["simulate", "--config", str(config), "--mjcf", str(robot_file),
                 "--out", str(out)]) == 0
    recorded = json.loads((out / "config.json").read_text())["source"]["simulation"]
    assert recorded == {"horizon": 0.1, "backend": "mjx", "mjcf": str(robot_file.resolve())}
    metrics = json.loads((out / "metrics.json").read_text())["per_scenario"]
    assert np.all(np.isfinite(metrics["progress"])) and len(metrics["progress"]) == 2

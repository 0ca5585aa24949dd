"""``jaxslide render``: the run folder read back, scenario K re-simulated as recorded, the
frames sampled at the frame rate, the contact arrow exactly while in contact, the GIF
written, and every bad input refused before any work; the renderer choice (MuJoCo where a GL
context works, else the top view, said in one line), the MuJoCo scene posed joint by joint by
name, its arrows and camera by hand, and a real MuJoCo render where GL works here (EGL: Mesa's
llvmpipe on a CPU machine, the driver's on a GPU one; skipped, saying why, without).

One module-scoped ``jaxslide simulate`` run (4 scenarios, 1.5 s) is rendered at 10 fps; the
reference is the whole batch simulated with ``record=True`` from the TOML file itself.
"""

import dataclasses
import json
import math
import os
import types
from pathlib import Path

import jax
import matplotlib
import numpy as np
import pytest
from PIL import Image, ImageSequence

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from jaxslide import render as rd
from jaxslide import render_mujoco as rm
from jaxslide.cli import _run_source, main
from jaxslide.config import load_run_config, read_toml
from jaxslide.geometry import BumperGeometry
from jaxslide.model.scenarios import generate_scenarios
from jaxslide.simulate import simulate

# The module-scoped fixtures are built once per worker: this file's tests stay on one xdist
# worker so that they are built once (make test runs --dist loadgroup).
pytestmark = pytest.mark.xdist_group("test_render")

HORIZON, FPS, COUNT = 1.5, 10, 4
CONFIG = f"[scenarios]\ncount = {COUNT}\nseed = 0\n[simulation]\nhorizon = {HORIZON}\n"
#: Robot and pedestrian positions of scenario K simulated alone against the same scenario in
#: the batch of 4 [m]: XLA:CPU rounding may depend on the batch size (float32; measured here:
#: equal).
POSE_TOLERANCE = 1e-5
#: Pedestrian forces, the same comparison [N] (measured: within 1e-5 N of 150 N peaks).
FORCE_TOLERANCE = 1e-3
#: Geometry of the drawn contact point and arrow against the plain formula [m].
GEOMETRY_TOLERANCE = 1e-5
#: Pedestrian's distance to its contact point against its radius [m]: they touch while in
#: contact, the leg compressed by at most a few centimetres.
TOUCH_TOLERANCE = 0.03
#: The tuned gains of the fake tuning run (within their SPEC §4 ranges).
TUNED = {"virtual_mass": 1.5, "tangential_damping": 0.0, "normal_damping": 4.0,
         "force_limit": 60.0, "activation_force": 15.0, "max_contact_speed": 0.9,
         "release_force": 10.0}


def _reference(params, sim, scenarios):
    """Every scenario's recorded trajectory (NumPy, batch axis in front)."""
    result = jax.device_get(simulate(params, scenarios, dataclasses.replace(sim, record=True)))
    return jax.tree_util.tree_map(np.asarray, result.trajectory)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A simulate run folder, its reference trajectories, the scenario K with the strongest
    contact, and that scenario rendered (GIF) at FPS."""
    base = tmp_path_factory.mktemp("render")
    config = base / "run.toml"
    config.write_text(CONFIG)
    folder = base / "sim"
    assert main(["simulate", "--config", str(config), "--out", str(folder)]) == 0
    loaded = load_run_config(config)
    scenarios = generate_scenarios(loaded.scenarios)
    reference = _reference(loaded.params, loaded.sim, scenarios)
    k = int(np.argmax(json.loads((folder / "metrics.json").read_text())
                      ["per_scenario"]["peak_force"]))
    out = base / "k.gif"
    done = rd.render(folder, k, out, fps=FPS, renderer="topview")
    return types.SimpleNamespace(base=base, config=config, folder=folder, loaded=loaded,
                                 scenarios=scenarios, reference=reference, k=k, out=out,
                                 done=done)


def test_simulate_writes_the_config_it_read(run):
    data = json.loads((run.folder / "config.json").read_text())
    assert data["source"] == read_toml(run.config)
    assert data["config_file"] == str(run.config.resolve())
    again = rd.load_run(run.folder).run
    assert again.scenarios == run.loaded.scenarios and again.sim == run.loaded.sim
    assert again.params.controller.sliding == run.loaded.params.controller.sliding


def test_estimator_files_are_stored_absolute(tmp_path, monkeypatch):
    """A relative estimator_weights (relative to the config's folder) is stored resolved, so
    the run folder reads back from anywhere."""
    from jaxslide.estimation.lstm import init_weights, save_weights

    (tmp_path / "cfg" / "w").mkdir(parents=True)
    weights = init_weights(jax.random.PRNGKey(0))
    save_weights(tmp_path / "cfg" / "w" / "lstm.npz", weights)
    config = tmp_path / "cfg" / "run.toml"
    config.write_text('[simulation]\nestimator = "lstm"\nestimator_weights = "w/lstm.npz"\n')
    source = _run_source(config)
    stored = source["simulation"]["estimator_weights"]
    assert stored == str((tmp_path / "cfg" / "w" / "lstm.npz").resolve())
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({"source": source}))
    monkeypatch.chdir(tmp_path / "run")
    loaded = rd.load_run(folder).run.params.estimator
    for a, b in zip(jax.tree_util.tree_leaves(loaded), jax.tree_util.tree_leaves(weights)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_render_reproduces_the_recorded_scenario(run):
    frames = run.done.frames
    dt = float(run.loaded.params.controller.time_step)
    n_periods = round(HORIZON / dt)
    expected = np.arange(0, n_periods, round(1 / (FPS * dt)))
    np.testing.assert_array_equal(frames.period, expected)
    np.testing.assert_allclose(frames.time, expected * dt, atol=1e-5)
    ref = jax.tree_util.tree_map(lambda x: x[run.k], run.reference)
    np.testing.assert_allclose(frames.pose, ref.pose[expected], atol=POSE_TOLERANCE)
    np.testing.assert_allclose(frames.ped_position, ref.ped_position[expected],
                               atol=POSE_TOLERANCE)
    np.testing.assert_allclose(frames.ped_force, ref.ped_force[expected], atol=FORCE_TOLERANCE)
    np.testing.assert_allclose(frames.path, ref.pose[:, :2], atol=POSE_TOLERANCE)
    # Another scenario of the batch differs: the index selects the scenario.
    other = jax.tree_util.tree_map(lambda x: x[(run.k + 1) % COUNT], run.reference)
    assert np.abs(frames.pose - other.pose[expected]).max() > 100 * POSE_TOLERANCE
    assert "gains: the config's" in run.done.scene.title and f"scenario {run.k}" in \
        run.done.scene.title


def test_gif_has_one_frame_per_sampled_period(run):
    assert run.done.out == run.out
    with Image.open(run.out) as gif:
        frames = list(ImageSequence.Iterator(gif))
        assert gif.info["duration"] == 1000 // FPS
        width, height = gif.size
    # Frames at 0, 0.1, …, 1.4 s: the last recorded period is at 1.495 s.
    assert len(frames) == math.floor((HORIZON - 0.005) * FPS) + 1 == 15
    assert (width, height) == tuple(round(x * rd.DPI) for x in rd.figure_size(run.done.scene))


def test_contact_arrow_exactly_while_in_contact(run):
    frames, scene = run.done.frames, run.done.scene
    contact = frames.ped_force > rd.CONTACT_DRAW_FORCE
    assert contact.any(1).any() and not contact.any(1).all()  # both kinds of frame
    np.testing.assert_array_equal(frames.in_contact, contact)
    fig, ax = plt.subplots()
    try:
        for i in range(len(frames.period)):
            rd.draw_frame(ax, frames, i, scene)
            arrows = [p for p in ax.patches if p.get_gid() == rd.ARROW_GID]
            points = [line for line in ax.lines if line.get_gid() == rd.CONTACT_POINT_GID]
            assert len(arrows) == len(points) == contact[i].sum(), i
    finally:
        plt.close(fig)
    # The contact point lies on the bumper circle towards the pedestrian, touching it, and
    # the arrow is -FORCE_ARROW_SCALE f_n along the normal, ending at the contact point.
    f, p = np.nonzero(contact)
    pose = frames.pose[f]
    centre = pose[:, :2] + scene.offset * np.stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])], -1)
    towards = frames.ped_position[f, p] - centre
    normal = towards / np.linalg.norm(towards, axis=-1, keepdims=True)
    np.testing.assert_allclose(frames.contact_point[f, p], centre + scene.radius * normal,
                               atol=GEOMETRY_TOLERANCE)
    gap = np.linalg.norm(frames.ped_position[f, p] - frames.contact_point[f, p], axis=-1)
    np.testing.assert_allclose(gap, scene.ped_radius[p], atol=TOUCH_TOLERANCE)
    np.testing.assert_allclose(frames.arrow[f, p],
                               -rd.FORCE_ARROW_SCALE * frames.ped_force[f, p, None] * normal,
                               atol=GEOMETRY_TOLERANCE)
    assert not frames.arrow[~contact].any()


def test_frame_data_on_a_made_up_trajectory():
    """A trajectory of 7 periods whose force crosses the drawing threshold: contact (and a
    non-zero arrow) exactly where f_n > CONTACT_DRAW_FORCE; the contact point c(γ) in W."""
    force = np.array([0.0, 0.05, 0.1, 0.11, 40.0, 0.0, 3.0])[:, None]
    gamma = np.full((7, 1), np.pi / 6)
    pose = np.tile([1.0, 2.0, np.pi / 2], (7, 1))
    traj = types.SimpleNamespace(
        time=np.arange(7) * 0.005, pose=pose, velocity=np.zeros((7, 2)),
        ped_position=np.zeros((7, 1, 2)), ped_force=force, contact_angle=gamma)
    geo = BumperGeometry()
    frames = rd.frame_data(traj, 0.005, 200, geo.radius, geo.offset)
    np.testing.assert_array_equal(frames.in_contact[:, 0], [0, 0, 0, 1, 1, 0, 1])
    np.testing.assert_array_equal(np.abs(frames.arrow).sum(-1)[:, 0] > 0, [0, 0, 0, 1, 1, 0, 1])
    # θ = π/2: robot x is world y. c(γ) = (l + r_b cos γ, r_b sin γ) → W (1 - c_y, 2 + c_x).
    cx, cy = geo.offset + geo.radius * np.cos(np.pi / 6), geo.radius * np.sin(np.pi / 6)
    np.testing.assert_allclose(frames.contact_point[4, 0], [1.0 - cy, 2.0 + cx], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(frames.arrow[4, 0]), 40.0 * rd.FORCE_ARROW_SCALE)


@pytest.mark.parametrize("n, fps, expected", [
    (300, 10, np.arange(0, 300, 20)), (300, 200, np.arange(300)), (7, 200, np.arange(7)),
    (300, 7, np.round(np.arange(11) * 200 / 7).astype(int)), (1, 25, [0])])
def test_sample_periods(n, fps, expected):
    np.testing.assert_array_equal(rd.sample_periods(n, 0.005, fps), expected)


def test_tune_folder_renders_the_tuned_gains(run, tmp_path):
    """A tuning run's folder (config.json as tuner.py writes it, with gains.json): the run
    tables of its source with the tuned gains, in tune.eval_mode; the trajectory is the
    reference simulated with those gains."""
    source = read_toml(run.config)
    source.update(tune={"method": "adam", "steps": 4}, objective={"risk": "mean"})
    folder = tmp_path / "tune"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps(
        {"source": source, "settings": {"eval_mode": "exact", "seed": 0},
         "objective": {"risk": "mean"}}))
    (folder / "gains.json").write_text(json.dumps(TUNED))
    loaded = rd.load_run(folder)
    sliding = loaded.run.params.controller.sliding
    assert {k: float(getattr(sliding, k)) for k in TUNED} == TUNED
    assert loaded.run.params.controller.mode == "exact" and "tuned" in loaded.gains
    done = rd.render(folder, run.k, tmp_path / "t.gif", fps=FPS, renderer="topview")
    ref = _reference(loaded.run.params, loaded.run.sim, run.scenarios)
    np.testing.assert_allclose(done.frames.pose, ref.pose[run.k][done.frames.period],
                               atol=POSE_TOLERANCE)
    assert np.abs(done.frames.pose - run.done.frames.pose).max() > 100 * POSE_TOLERANCE
    assert f"tuned ({folder / 'gains.json'})" in done.scene.title
    assert done.scene.force_limit == TUNED["force_limit"]


def test_distance_to_path_by_hand():
    path = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]])  # an L
    points = np.array([[1.0, 1.0], [3.0, 3.0], [-1.0, 0.0], [1.5, -0.5], [2.0, 1.0]])
    np.testing.assert_allclose(rd.distance_to_path(points, path),
                               [1.0, math.sqrt(2.0), 1.0, 0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(rd.distance_to_path(points[:2], path[:1]),
                               [math.sqrt(2.0), math.sqrt(18.0)], atol=1e-12)
    # A repeated point (a robot standing still) is a zero-length segment, not a division by 0.
    np.testing.assert_allclose(rd.distance_to_path([[0.0, 1.0]], path[[0, 0, 1]]), [1.0])


#: Made-up crowd of the crop test: 25 frames, the robot driving 4.8 m along +x; a bystander
#: 1 m beside the path, one 8 m aside, and a crosser walking through the path from y = -6 m to
#: +6 m at x = 2 m (0.5 m per frame: at |y| = 2 m, CROP_REACH, exactly at frames 8 and 16).
CROP_FRAMES, CROP_PED_RADIUS = 25, 0.2


def _crop_frames():
    n = CROP_FRAMES
    x = np.linspace(0.0, 4.8, n)
    pose = np.stack([x, np.zeros(n), np.zeros(n)], -1)
    crosser = np.stack([np.full(n, 2.0), np.linspace(-6.0, 6.0, n)], -1)
    peds = np.stack([np.tile([2.0, 1.0], (n, 1)), np.tile([3.0, 8.0], (n, 1)), crosser], 1)
    return _made_up_frames(pose, peds, np.zeros((n, 3)), np.zeros((n, 3)))


def test_crop_auto_holds_the_path_and_the_pedestrians_near_it():
    """``crop="auto"``: the limits by hand (the robot's circle along the path, the near
    bystander, the crosser only while within CROP_REACH of the path, the attractor on the
    path; no widening at this aspect); the far bystander and a far attractor left out.
    ``crop="full"`` (the default of scene_of, today's view) holds them."""
    assert rd.CROP_REACH == 2.0  # the expected limits below are worked out for 2 m
    frames, geo = _crop_frames()
    radius = np.full(3, CROP_PED_RADIUS)
    reach, m = geo.offset + geo.radius, rd.VIEW_MARGIN

    def scene(attractor, crop):
        return rd.scene_of(frames, geo.radius, geo.offset, radius, np.array(attractor), 45.0,
                           "t", crop=crop)

    auto = scene([4.8, 0.0], "auto")
    expected = (-reach - m, 4.8 + reach + m, -2.0 - CROP_PED_RADIUS - m,
                2.0 + CROP_PED_RADIUS + m)
    np.testing.assert_allclose(auto.limits, expected, atol=GEOMETRY_TOLERANCE)
    # An attractor 15 m beyond the path's end does not widen the auto view.
    np.testing.assert_allclose(scene([20.0, 0.0], "auto").limits, expected,
                               atol=GEOMETRY_TOLERANCE)
    full = scene([20.0, 0.0], "full")
    _, x1, y0, y1 = full.limits
    assert x1 >= 20.0 + m and y1 >= 8.0 + CROP_PED_RADIUS + m and y0 <= -6.0 - m
    default = rd.scene_of(frames, geo.radius, geo.offset, radius, np.array([20.0, 0.0]), 45.0,
                          "t")
    assert default.limits == full.limits
    with pytest.raises(ValueError, match="--crop tight: expected one of auto, full"):
        scene([4.8, 0.0], "tight")


@pytest.mark.slow
def test_crowd_run_title_names_the_planner_and_auto_crops(run, tmp_path):
    """A crowd run (configs/crowd.toml's tables, 1 scenario of 1 s, the modulated DS): the
    title names the planner (the linear-DS run's does not); the default crop's view holds the
    robot's path and every pedestrian sample within CROP_REACH of it, and is smaller than the
    full view, which leaves out none of the crowd's far walkers."""
    source = read_toml(Path(__file__).resolve().parents[1] / "configs" / "crowd.toml")
    source["scenarios"].update(count=1)
    source["simulation"].update(horizon=1.0, planner="modulated_ds")
    folder = tmp_path / "crowd"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({"source": source}))
    done = rd.render(folder, 0, tmp_path / "crowd.gif", fps=4, renderer="topview")
    assert "planner modulated_ds, sliding_ds (exact)" in done.scene.title
    assert "planner" not in run.done.scene.title
    frames, scene = done.frames, done.scene
    assert frames.ped_position.shape[1] == 8
    x0, x1, y0, y1 = scene.limits
    reach = scene.offset + scene.radius

    def inside(points, pad):
        points = np.asarray(points).reshape(-1, 2)
        return ((points[:, 0] - pad >= x0 - 1e-9) & (points[:, 0] + pad <= x1 + 1e-9)
                & (points[:, 1] - pad >= y0 - 1e-9) & (points[:, 1] + pad <= y1 + 1e-9))

    assert inside(frames.path, reach).all()
    polyline = frames.path[np.unique(np.append(frames.period, len(frames.path) - 1))]
    for j in range(8):
        near = rd.distance_to_path(frames.ped_position[:, j], polyline) <= rd.CROP_REACH
        assert inside(frames.ped_position[near, j], scene.ped_radius[j]).all(), j
    full = rd.scene_of(frames, scene.radius, scene.offset, scene.ped_radius, scene.attractor,
                       scene.force_limit, scene.title, crop="full")
    f0, f1, g0, g1 = full.limits
    assert (f1 - f0) * (g1 - g0) > 4 * (x1 - x0) * (y1 - y0)
    assert not inside(frames.ped_position, 0.0).all()  # someone is out of the auto view
    assert f0 <= frames.ped_position[..., 0].min() and f1 >= frames.ped_position[..., 0].max()
    assert g0 <= frames.ped_position[..., 1].min() and g1 >= frames.ped_position[..., 1].max()


def _refused(argv, capsys, message):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxslide: error: ") and message in err, err


@pytest.fixture
def no_simulation(monkeypatch):
    """Any simulation fails the test: the inputs must be refused before any work."""
    def forbidden(*args, **kwargs):
        raise AssertionError("simulated before checking the inputs")
    monkeypatch.setattr(rd, "simulate_scenario", forbidden)


def test_bad_inputs_are_refused_before_any_work(run, tmp_path, capsys, no_simulation):
    gif = str(tmp_path / "x.gif")
    folder = str(run.folder)
    _refused(["render", str(tmp_path / "nope"), "--scenario", "0", "--out", gif], capsys,
             f"RUN {tmp_path / 'nope'}: no such folder")
    empty = tmp_path / "empty"
    empty.mkdir()
    _refused(["render", str(empty), "--scenario", "0", "--out", gif], capsys,
             "it has no config.json")
    (empty / "gains.json").write_text(json.dumps(TUNED))
    _refused(["render", str(empty), "--scenario", "0", "--out", gif], capsys,
             "it has gains.json but no config.json")
    (empty / "config.json").write_text(json.dumps({"settings": {}}))
    _refused(["render", str(empty), "--scenario", "0", "--out", gif], capsys,
             'no "source" table')
    for k in (str(COUNT), "-1"):
        _refused(["render", folder, "--scenario", k, "--out", gif], capsys,
                 f"--scenario {k}: the run has {COUNT} scenarios; expected an index in "
                 f"[0, {COUNT - 1}]")
    _refused(["render", folder, "--scenario", "0", "--out", str(tmp_path / "x.png")], capsys,
             "expected a file ending in .gif or .mp4, got '.png'")
    _refused(["render", folder, "--scenario", "0", "--out", str(tmp_path)], capsys,
             "is a folder; give a file name")
    for fps in ("0", "201"):
        _refused(["render", folder, "--scenario", "0", "--out", gif, "--fps", fps], capsys,
                 f"--fps {fps}: expected an integer in [1, 200]")
    _refused(["render", folder, "--scenario", "0", "--out", gif, "--horizon", "0.001"], capsys,
             "--horizon: simulation.horizon")
    _refused(["render", folder, "--scenario", "0", "--out", gif, "--crop", "bogus"], capsys,
             "--crop bogus: expected one of auto, full")
    assert not (tmp_path / "x.gif").exists()


def test_mp4_needs_ffmpeg(run, tmp_path, capsys, monkeypatch, no_simulation):
    from matplotlib import animation

    monkeypatch.setattr(animation.writers, "is_available", lambda name: name != "ffmpeg")
    _refused(["render", str(run.folder), "--scenario", "0", "--out", str(tmp_path / "x.mp4")],
             capsys, "writing .mp4 needs ffmpeg, which matplotlib does not find (install it, "
                     "or write a .gif)")


# --- The renderer choice and the MuJoCo renderer --------------------------------------------

#: What mujoco.Renderer raises without a working EGL (measured on a machine without libEGL).
NO_EGL = "'NoneType' object has no attribute 'eglGetCurrentContext'"
#: Poses and positions set through qpos against the bodies' positions after mj_forward [m]
#: (float64 arithmetic on both sides: rounding only).
QPOS_TOLERANCE = 1e-12
#: A test image [px]: large enough that the 3 cm arrow shaft is a few pixels wide.
TEST_WIDTH, TEST_HEIGHT = 400, 300
#: A pixel is the arrow's red where R > RED_RATIO · max(G, B) and R > MIN_LEVEL (of 255; the
#: bumper's orange has R ≈ 2 G); the arrow's projected midpoint lies within PIXEL_REACH pixels
#: of such a pixel (without the arrow: not, measured). The pedestrian's leg (blue at alpha 0.5
#: over the grey floor) raises B - R at its projected centre by more than BLUE_STEP against
#: the floor alone (measured with llvmpipe: by 33).
RED_RATIO, MIN_LEVEL, PIXEL_REACH, BLUE_STEP = 3.0, 80, 3, 20.0


class _NoGL:
    """mujoco.Renderer as it fails on a machine without a GL context."""

    def __init__(self, *args, **kwargs):
        raise AttributeError(NO_EGL)


@pytest.fixture
def no_gl(monkeypatch):
    """MuJoCo's Renderer fails as it does without EGL: the probe must catch it."""
    mujoco = rm._mujoco()
    monkeypatch.setattr(mujoco, "Renderer", _NoGL)
    return f"no GL backend ({rm.GL_NAMES[rm.select_gl()]}: AttributeError: {NO_EGL})"


def test_probe_reports_why_gl_fails(no_gl):
    assert rm.gl_unavailable() == no_gl


def test_auto_falls_back_to_the_top_view_saying_why(run, tmp_path, capsys, no_gl):
    """The command (``render`` with its default ``renderer="auto"``) says why in one line and
    writes the top view: the fixture's GIF (drawn with ``renderer="topview"``) frame for
    frame in size and count."""
    out = tmp_path / "auto.gif"
    assert main(["render", str(run.folder), "--scenario", str(run.k), "--out", str(out),
                 "--fps", str(FPS)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == f"--renderer auto: {no_gl}; drawing the top view", lines
    with Image.open(out) as gif, Image.open(run.out) as topview:
        assert gif.size == topview.size and gif.n_frames == topview.n_frames == 15


def test_mujoco_without_gl_is_refused_before_any_work(run, tmp_path, no_gl, no_simulation):
    out = tmp_path / "m.gif"
    with pytest.raises(ValueError) as refused:
        rd.render(run.folder, run.k, out, fps=FPS, renderer="mujoco")
    assert str(refused.value).startswith(
        f"--renderer mujoco: MuJoCo's offscreen renderer cannot run here: {no_gl}. Set "
        f"MUJOCO_GL"), refused.value
    assert "--renderer topview" in str(refused.value)
    with pytest.raises(ValueError, match=r"--renderer opengl: expected one of auto, mujoco, "
                                         r"topview"):
        rd.render(run.folder, run.k, out, fps=FPS, renderer="opengl")
    assert not out.exists()


#: mujoco imported first, without MUJOCO_GL or a display (its default: GLFW), then the probe.
GLFW_FIRST = """
import os
for name in ("MUJOCO_GL", "DISPLAY", "PYOPENGL_PLATFORM"):
    os.environ.pop(name, None)
import mujoco
from mujoco.rendering.classic import gl_context
before = gl_context.GLContext.__module__
from jaxslide import render_mujoco as rm
print(before, rm.select_gl(), os.environ["MUJOCO_GL"], gl_context.GLContext.__module__,
      rm.gl_unavailable() is None)
"""


def test_select_gl_sets_egl_without_a_display(monkeypatch):
    """Without a display, EGL, also where mujoco was imported first and took GLFW (in a fresh
    interpreter: the choice is made at mujoco's import); with one, MUJOCO_GL is left alone."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", GLFW_FIRST], capture_output=True, text=True,
                          env=dict(os.environ), timeout=120, check=True)
    printed = done.stdout.split()
    assert printed[:4] == ["mujoco.glfw", "egl", "egl", "mujoco.egl"], done.stdout + done.stderr
    if rm.select_gl() == "egl":  # this process's EGL probe: the same answer
        assert printed[4] == str(rm.gl_unavailable() is None), done.stdout + done.stderr
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setenv("DISPLAY", ":0")
    rm.select_gl()
    assert "MUJOCO_GL" not in os.environ


def _made_up_frames(pose, ped_position, force, gamma):
    """Frames of a made-up trajectory (no batch axis): pose (T, 3), ped_position (T, P, 2),
    force and gamma (T, P), at 200 fps (one frame per period)."""
    pose, force = np.asarray(pose, float), np.asarray(force, float)
    n = pose.shape[0]
    traj = types.SimpleNamespace(
        time=np.arange(n) * 0.005, pose=pose, velocity=np.zeros((n, 2)),
        ped_position=np.asarray(ped_position, float), ped_force=force,
        contact_angle=np.asarray(gamma, float))
    geo = BumperGeometry()
    return rd.frame_data(traj, 0.005, 200, geo.radius, geo.offset), geo


def _model(n_peds=2, extra_joint=False):
    """The render model (Qolo's generated robot), or with ``extra_joint`` the bare MJCF with one
    more joint ``bumper_lift`` on the bumper (qpos0 = its ref, 0.01 m) between the mount's and
    the pedestrians' joints, as a user's robot file might have."""
    from jaxslide.model import mjx_backend

    model = rm.render_model(mjx_backend.QOLO, [0.1, 0.08][:n_peds], [4.5, 0.0], [0.0, 0.0, 0.0],
                            0.005, TEST_WIDTH, TEST_HEIGHT)
    if not extra_joint:
        return model
    mujoco = rm._mujoco()
    from jaxslide.model.mjx_backend import qolo_mjcf

    spec = mujoco.MjSpec.from_string(qolo_mjcf(n_peds, 0.005))
    bumper = spec.body("bumper")
    bumper.add_joint(name="bumper_lift", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0.0, 0.0, 1.0],
                     ref=0.01)
    return spec.compile()


@pytest.mark.parametrize("extra_joint", [False, True])
def test_frame_qpos_sets_each_joint_by_name(extra_joint):
    mujoco = rm._mujoco()
    frames, geo = _made_up_frames([[1.0, 2.0, 0.5], [-0.5, 0.25, -2.0]],
                                  [[[3.0, 4.0], [5.0, 6.0]], [[-1.0, 0.5], [0.0, -7.0]]],
                                  np.zeros((2, 2)), np.zeros((2, 2)))
    model = _model(extra_joint=extra_joint)
    data = mujoco.MjData(model)
    for i, (x, y, theta) in enumerate(frames.pose):
        qpos = rm.frame_qpos(model, frames, i)
        hand = {"base_x": x, "base_y": y, "base_yaw": theta,
                "pedestrian_0_x": frames.ped_position[i, 0, 0],
                "pedestrian_0_y": frames.ped_position[i, 0, 1],
                "pedestrian_1_x": frames.ped_position[i, 1, 0],
                "pedestrian_1_y": frames.ped_position[i, 1, 1],
                # The mount's joints, unknown to the frame: their qpos0.
                "bumper_x": 0.0, "bumper_y": 0.0, "bumper_yaw": 0.0}
        if extra_joint:
            hand["bumper_lift"] = 0.01  # unknown to the frame: its qpos0
            assert model.joint("pedestrian_0_x").qposadr[0] == 7  # after bumper_lift
        assert model.nq == len(hand)
        for name, value in hand.items():
            assert qpos[model.joint(name).qposadr[0]] == value, name
        data.qpos[:] = qpos
        mujoco.mj_forward(model, data)
        np.testing.assert_allclose(data.body("base").xpos, [x, y, 0.0], atol=QPOS_TOLERANCE)
        np.testing.assert_allclose(data.body("base").xquat,
                                   [np.cos(theta / 2), 0.0, 0.0, np.sin(theta / 2)],
                                   atol=QPOS_TOLERANCE)
        # At qpos0 (its ref) a mount's joint leaves the bumper where the MJCF puts it.
        np.testing.assert_allclose(
            data.body("bumper").xpos,
            [x + geo.offset * np.cos(theta), y + geo.offset * np.sin(theta), 0.0],
            atol=QPOS_TOLERANCE)
        for j in range(2):
            np.testing.assert_allclose(data.body(f"pedestrian_{j}").xpos,
                                       [*frames.ped_position[i, j], 0.0], atol=QPOS_TOLERANCE)


def test_frame_qpos_names_a_missing_joint():
    frames, _ = _made_up_frames([[0.0, 0.0, 0.0]], [[[1.0, 0.0], [2.0, 0.0]]],
                                np.zeros((1, 2)), np.zeros((1, 2)))
    with pytest.raises(ValueError, match="the render model has no joint 'pedestrian_1_x'"):
        rm.frame_qpos(_model(n_peds=1), frames, 0)


def test_arrow_segment_and_scene_geoms_by_hand():
    """θ = 0 at (1, 2), γ = 0, 50 N: c = (1 + l + r_b, 2); the arrow, 0.2 m long, runs from
    (c_x + 0.2, 2) to c at the height given; the scene gets an arrow from there to there and a
    sphere at c, and nothing without contact."""
    mujoco = rm._mujoco()
    frames, geo = _made_up_frames([[1.0, 2.0, 0.0]] * 2, [[[3.0, 2.0]]] * 2, [[50.0], [0.0]],
                                  [[0.0], [0.0]])
    c = 1.0 + geo.offset + geo.radius
    length = 50.0 * rd.FORCE_ARROW_SCALE
    start, end = rm.arrow_segment(frames, 0, 0, 0.3)
    np.testing.assert_allclose(start, [c + length, 2.0, 0.3], atol=GEOMETRY_TOLERANCE)
    np.testing.assert_allclose(end, [c, 2.0, 0.3], atol=GEOMETRY_TOLERANCE)
    model = _model(n_peds=1)
    scene = mujoco.MjvScene(model, maxgeom=50)
    assert rm.add_contacts(scene, frames, 1, 0.3) == 0 and scene.ngeom == 0
    assert rm.add_contacts(scene, frames, 0, 0.3) == 1 and scene.ngeom == 2
    arrow, point = scene.geoms[0], scene.geoms[1]
    assert arrow.type == mujoco.mjtGeom.mjGEOM_ARROW
    np.testing.assert_allclose(arrow.pos, start, atol=GEOMETRY_TOLERANCE)
    # The arrow geom's z axis, times its length, is end - start.
    np.testing.assert_allclose(np.asarray(arrow.mat)[:, 2] * arrow.size[2], end - start,
                               atol=GEOMETRY_TOLERANCE)
    assert arrow.size[0] == arrow.size[1] == rm.ARROW_WIDTH
    assert point.type == mujoco.mjtGeom.mjGEOM_SPHERE
    np.testing.assert_allclose(point.pos, end, atol=GEOMETRY_TOLERANCE)
    np.testing.assert_allclose(point.rgba, rm.CONTACT_RGBA, atol=1e-6)


def test_camera_by_hand_and_tracking_the_base():
    pos, axes = rm.camera_frame(0.0, 0.0, 2.0, [1.0, 0.0, 0.5])
    np.testing.assert_allclose(pos, [-1.0, 0.0, 0.5], atol=GEOMETRY_TOLERANCE)
    np.testing.assert_allclose(axes, [[0, -1, 0], [0, 0, 1]], atol=GEOMETRY_TOLERANCE)
    pos, axes = rm.camera_frame(np.pi / 2, np.pi / 2, 3.0, [0.0, 0.0, 0.0])  # straight down
    np.testing.assert_allclose(pos, [0.0, 0.0, 3.0], atol=GEOMETRY_TOLERANCE)
    np.testing.assert_allclose(axes, [[1, 0, 0], [0, 1, 0]], atol=GEOMETRY_TOLERANCE)
    # In the model: an offset from the base fixed in W, looking at the point above the axle.
    mujoco = rm._mujoco()
    model = _model()
    frames, _ = _made_up_frames([[1.0, 2.0, 0.7]], [[[3.0, 4.0], [5.0, 6.0]]],
                                np.zeros((1, 2)), np.zeros((1, 2)))
    data = mujoco.MjData(model)
    data.qpos[:] = rm.frame_qpos(model, frames, 0)
    mujoco.mj_forward(model, data)
    azimuth = np.radians(rm.CAMERA_AZIMUTH)  # the attractor lies along +x from the start
    pos, axes = rm.camera_frame(azimuth, np.radians(rm.CAMERA_ELEVATION), rm.CAMERA_DISTANCE,
                                [0.0, 0.0, rm.CAMERA_TARGET_HEIGHT])
    camera = data.camera(rm.CAMERA)
    np.testing.assert_allclose(camera.xpos, pos + [1.0, 2.0, 0.0], atol=1e-9)
    mat = camera.xmat.reshape(3, 3)
    np.testing.assert_allclose(mat[:, :2].T, axes, atol=1e-9)
    sight = np.array([1.0, 2.0, rm.CAMERA_TARGET_HEIGHT]) - camera.xpos
    np.testing.assert_allclose(-mat[:, 2], sight / np.linalg.norm(sight), atol=1e-9)


def _pixel(model, data, point, width, height):
    """(row, column) of the world point ``point`` in the image of the camera CAMERA."""
    camera = data.camera(rm.CAMERA)
    local = camera.xmat.reshape(3, 3).T @ (np.asarray(point) - camera.xpos)
    f = (height / 2) / np.tan(np.radians(model.camera(rm.CAMERA).fovy[0]) / 2)
    return (round(height / 2 - f * local[1] / -local[2]),
            round(width / 2 + f * local[0] / -local[2]))


def _near(mask, pixel):
    r, c = pixel
    return mask[max(r - PIXEL_REACH, 0):r + PIXEL_REACH + 1,
                max(c - PIXEL_REACH, 0):c + PIXEL_REACH + 1].any()


def test_mujoco_really_renders(run, tmp_path):
    """Where MuJoCo can render here: a made-up contact frame shows the red arrow where its
    midpoint projects and the pedestrian's leg where it stands, the frame without contact no
    red at all and the leg gone; and ``render`` writes the run's scenario as a GIF of MuJoCo
    frames."""
    reason = rm.gl_unavailable()
    if reason is not None:
        pytest.skip(f"MuJoCo cannot render here: {reason}")
    frames, _ = _made_up_frames([[0.0, 0.0, 0.0]] * 2, [[[-0.5, -1.2]], [[-3.0, 3.0]]],
                                [[100.0], [0.0]], [[-np.pi / 4], [0.0]])
    scene = rd.scene_of(frames, 0.33, 0.2425, np.array([0.1]), np.array([4.5, 0.0]), 45.0,
                        "made up")
    from jaxslide.model import mjx_backend

    view = rm.MujocoView(mjx_backend.QOLO, frames, scene, 0.005, TEST_WIDTH, TEST_HEIGHT)
    try:
        contact, free = view.render(0), view.render(1)
        mujoco = rm._mujoco()
        data = view.data
        data.qpos[:] = rm.frame_qpos(view.model, frames, 0)
        mujoco.mj_forward(view.model, data)
        start, end = rm.arrow_segment(frames, 0, 0, rm.bumper_top(view.model, data))
        middle = _pixel(view.model, data, (start + end) / 2, TEST_WIDTH, TEST_HEIGHT)
        leg = _pixel(view.model, data, [-0.5, -1.2, 0.5], TEST_WIDTH, TEST_HEIGHT)
        view.draw(0)
        assert view.ax.texts[0].get_text() == "\n".join(rd.status_lines(frames, 0, scene))
    finally:
        view.close()
    assert contact.shape == (TEST_HEIGHT, TEST_WIDTH, 3)
    for row, column in (middle, leg):
        assert 0 <= row < TEST_HEIGHT and 0 <= column < TEST_WIDTH, (row, column)
    r, g, b = (x.astype(float) for x in np.moveaxis(contact, -1, 0))
    red = (r > RED_RATIO * np.maximum(g, b)) & (r > MIN_LEVEL)
    assert _near(red, middle), (middle, np.argwhere(red)[:5])
    r, g, b = (x.astype(float) for x in np.moveaxis(free, -1, 0))
    assert not ((r > RED_RATIO * np.maximum(g, b)) & (r > MIN_LEVEL)).any()
    # The pedestrian's leg where frame 0 puts it (blue over the grey floor), gone in frame 1.
    blue = [float(image[leg][2]) - float(image[leg][0]) for image in (contact, free)]
    assert blue[0] - blue[1] > BLUE_STEP, blue
    # The command's path: the run's scenario (2 fps: 3 frames), MuJoCo's figure and size.
    done = rd.render(run.folder, run.k, tmp_path / "m.gif", fps=2, renderer="mujoco")
    assert done.renderer == "mujoco"
    with Image.open(done.out) as gif:
        assert gif.n_frames == len(done.frames.period) == 3
        assert gif.size == tuple(round(x * rd.DPI) for x in rm.figure_size())

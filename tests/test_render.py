"""``jaxslide render``: the run folder read back, scenario K re-simulated as recorded, the
frames sampled at the frame rate, the contact arrow exactly while in contact, the GIF
written, and every bad input refused before any work.

One module-scoped ``jaxslide simulate`` run (4 scenarios, 1.5 s) is rendered at 10 fps; the
reference is the whole batch simulated with ``record=True`` from the TOML file itself.
"""

import dataclasses
import json
import math
import types

import jax
import matplotlib
import numpy as np
import pytest
from PIL import Image, ImageSequence

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from jaxslide import render as rd
from jaxslide.cli import _run_source, main
from jaxslide.config import load_run_config, read_toml
from jaxslide.geometry import BumperGeometry
from jaxslide.model.scenarios import generate_scenarios
from jaxslide.simulate import simulate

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
    done = rd.render(folder, k, out, fps=FPS)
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
    done = rd.render(folder, run.k, tmp_path / "t.gif", fps=FPS)
    ref = _reference(loaded.run.params, loaded.run.sim, run.scenarios)
    np.testing.assert_allclose(done.frames.pose, ref.pose[run.k][done.frames.period],
                               atol=POSE_TOLERANCE)
    assert np.abs(done.frames.pose - run.done.frames.pose).max() > 100 * POSE_TOLERANCE
    assert f"tuned ({folder / 'gains.json'})" in done.scene.title
    assert done.scene.force_limit == TUNED["force_limit"]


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
    assert not (tmp_path / "x.gif").exists()


def test_mp4_needs_ffmpeg(run, tmp_path, capsys, monkeypatch, no_simulation):
    from matplotlib import animation

    monkeypatch.setattr(animation.writers, "is_available", lambda name: name != "ffmpeg")
    _refused(["render", str(run.folder), "--scenario", "0", "--out", str(tmp_path / "x.mp4")],
             capsys, "writing .mp4 needs ffmpeg, which matplotlib does not find (install it, "
                     "or write a .gif)")

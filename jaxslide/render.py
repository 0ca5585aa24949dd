"""``jaxslide render``: one scenario of a run, re-simulated with its trajectory recorded and
animated as a top view of the world frame W (matplotlib, Agg), written as a GIF or an MP4.

A run folder is the output of ``jaxslide simulate`` (its ``config.json`` holds the run
config's tables as read, estimator files made absolute) or of ``jaxslide tune`` (its
``config.json`` holds the tuning config's tables under ``"source"`` and the settings; its
``gains.json`` the tuned gains). :func:`load_run` rebuilds the run config from it, scenario K
of ``[scenarios]`` is drawn from the same seed and simulated alone with ``record=True``
(:func:`simulate_scenario`), the control periods are sampled at the frame rate
(:func:`sample_periods`, :func:`frame_data`) and each frame is drawn by :func:`draw_frame`.

What a frame shows, all from the planar model's own geometry (:mod:`jaxslide.geometry`,
:mod:`jaxslide.model.planar`): the robot as the circle of radius r_b centred l ahead of the
axle that the contact model collides with, its front half |γ| ≤ π/2 the sensed bumper arc
and its back half the rigid hull (the planar model has no other outline); the axle midpoint
and the heading; each pedestrian as a circle of its radius; while a pedestrian touches the
robot, the contact point c(γ) and an arrow of the normal force the pedestrian applies to the
robot (length ∝ f_n, :data:`FORCE_ARROW_SCALE`, its scale in the legend); the path of the
axle so far; the attractor; and a text box with t, v, ω, F_c (the summed normal contact
force) against the force limit F_n, and γ.

The top view's limits are fixed for the whole animation (:func:`scene_of`, the command's
``--crop``): ``full`` holds everything drawn at every frame (the robot along its path, every
pedestrian at every frame, the attractor, the arrows); ``auto`` (the default) holds the robot
along its path, the arrows, and each pedestrian (and the attractor) only while its centre is
within :data:`CROP_REACH` of the robot's path. In a crowd run (``configs/crowd.toml``) the
crossers start up to about 7 m to the side and the counter-flowing walkers 13 m ahead, so the
full view is some 15 m across and the robot and the contact are a few pixels; the bystanders
within reach of the path, the target and the screen stay in the auto view. In a
single-pedestrian run the pedestrian is near the path, so auto differs from full only by an
attractor (or a pedestrian's far start) more than :data:`CROP_REACH` from the path. The
title names the planner when it is not the linear DS (``[simulation] planner``).

Two renderers draw the same :class:`Frames` through the same matplotlib writers (``renderer``
of :func:`render`, the command's ``--renderer``): ``topview``, this module's
:func:`draw_frame`, and ``mujoco``, MuJoCo's offscreen renderer of the MJX backend's MJCF
(:mod:`jaxslide.render_mujoco`), which needs a GL backend (EGL on a machine without a
display). ``auto`` (the default) takes ``mujoco`` where a GL context can be created and
otherwise prints why and draws the top view (:func:`choose_renderer`, before the simulation).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxslide.config import ConfigError, RunConfig, run_config_from_dict
from jaxslide.config.read import read_json_object
from jaxslide.config.run import RUN_TABLES, planner_from_dict
from jaxslide.control.smooth import MODES

#: The ``--renderer`` choices: ``auto`` is ``mujoco`` where MuJoCo can render, else ``topview``.
RENDERERS = ("auto", "mujoco", "topview")
#: Output formats by file suffix, and the matplotlib writer of each.
WRITERS = {".gif": "pillow", ".mp4": "ffmpeg"}
#: Default frames per second of the animation.
DEFAULT_FPS = 25
#: The run folder's files.
CONFIG_FILE, GAINS_FILE = "config.json", "gains.json"
#: A tuning run's tuned planner parameters, where it tuned any (jaxslide.tune.tuner).
PLANNER_FILE = "planner.json"
#: Length of the force arrow per newton of normal contact force [m/N] (100 N ↦ 0.4 m).
FORCE_ARROW_SCALE = 0.004
#: Normal force above which a pedestrian counts as in contact and gets the contact point and
#: the arrow [N]. The contact model's smooth onset (w softplus(δ / w), w = 1 mm) gives a few
#: newtons at touch and a force that is positive but below 0.1 N from about 4 mm apart.
CONTACT_DRAW_FORCE = 0.1
#: Margin around everything the animation shows [m].
VIEW_MARGIN = 0.3
#: Width of the view, of the side column (legend and text box) [in], the view's height range
#: [in] (it follows the scene's aspect within it) and the frames' resolution [dots per inch].
VIEW_WIDTH, SIDE_WIDTH, VIEW_HEIGHTS, DPI = 6.0, 2.6, (2.5, 6.0), 100
#: The ``--crop`` choices (see the module docstring) and the default.
CROPS, DEFAULT_CROP = ("auto", "full"), "auto"
#: ``--crop auto``: a pedestrian (or the attractor) counts towards the view limits at the
#: frames where its centre lies within this distance of the robot's axle path [m]. 2 m holds
#: the crowd family's bystanders and walkers beside the path (lateral offsets 0.8–1.6 m,
#: CROWD_LATERAL_RANGE; the adversary 1.0–1.4 m, ADVERSARY_SIDE_RANGE) and any pedestrian
#: that can reach the robot within about 2 s.
CROP_REACH = 2.0
#: The planner a title does not name (the default of ``[simulation] planner``).
DEFAULT_PLANNER = "linear_ds"


class RunSource(NamedTuple):
    """What a run folder holds: the run config to re-simulate and a line saying which
    gains it has (for the title)."""

    run: RunConfig
    gains: str


def _source_tables(config: dict, path: Path) -> dict:
    source = config.get("source")
    if not isinstance(source, dict):
        raise ConfigError(f"{path}: no \"source\" table (the run config as read); was it "
                          f"written by jaxslide simulate or jaxslide tune?")
    return source


def load_run(run_dir: str | Path) -> RunSource:
    """The run config of the folder ``run_dir`` (see the module docstring).

    A ``jaxslide simulate`` folder: ``config.json``'s ``"source"`` as the run config, relative
    estimator files taken from the folder. A ``jaxslide tune`` folder (``gains.json`` beside
    ``config.json``): the source's run tables with the gains of ``gains.json`` and the
    controller in ``tune.eval_mode`` (the mode the tuned gains were scored in); relative
    estimator files are taken from the working folder, as the tuner took them. A missing
    folder or file raises FileNotFoundError, an invalid one :class:`ConfigError`, each
    naming it.
    """
    folder = Path(run_dir)
    if not folder.is_dir():
        raise FileNotFoundError(f"RUN {run_dir}: no such folder (the --out folder of jaxslide "
                                f"simulate or jaxslide tune)")
    config_path, gains_path = folder / CONFIG_FILE, folder / GAINS_FILE
    if not config_path.is_file():
        tail = (f"it has {GAINS_FILE} but no {CONFIG_FILE} (a tuning run's resolved config)"
                if gains_path.is_file() else
                f"it has no {CONFIG_FILE} (written by jaxslide simulate and jaxslide tune)")
        raise FileNotFoundError(f"RUN {run_dir}: {tail}")
    config = read_json_object(config_path, "run's config.json")
    source = _source_tables(config, config_path)
    tuned = gains_path.is_file()
    try:
        if not tuned:
            return RunSource(run_config_from_dict(source, base=folder),
                             "gains: the config's [controller.gains]")
        run = run_config_from_dict({k: v for k, v in source.items() if k in RUN_TABLES})
        settings = config.get("settings")
        settings = settings if isinstance(settings, dict) else {}
        mode = settings.get("eval_mode", run.params.controller.mode)
        if mode not in MODES:
            raise ConfigError(f"settings.eval_mode = {mode!r}: expected one of {list(MODES)}")
    except ConfigError as e:
        raise ConfigError(f"{config_path}: {e}") from None
    from jaxslide.export import read_gains  # names gains.json in its errors

    controller = run.params.controller.replace(sliding=read_gains(gains_path), mode=mode)
    params = run.params.replace(controller=controller)
    described = f"gains: tuned ({gains_path}), in tune.eval_mode"
    planner_path = folder / PLANNER_FILE
    if planner_path.is_file():
        params = params.replace(planner=read_tuned_planner(planner_path, run))
        described += f"; planner parameters: tuned ({planner_path})"
    return RunSource(dataclasses.replace(run, params=params), described)


def read_tuned_planner(path: Path, run):
    """The planner parameters of a tuning run's ``planner.json`` ({"planner": stage name,
    "params": {field: value}}) applied to ``run``'s, checked: the stage must be the run's,
    the fields its own and each value in the field's range (the type's own check)."""
    doc = read_json_object(path, "tuned planner file")
    if doc.get("planner") != run.sim.planner:
        raise ConfigError(f"{path}: planner = {doc.get('planner')!r}, but the run's planner "
                          f"stage is {run.sim.planner!r}")
    values = doc.get("params")
    if not isinstance(values, dict):
        raise ConfigError(f"{path}: 'params' must be a table of the planner's fields")
    current = {f.name: getattr(run.params.planner, f.name)
               for f in dataclasses.fields(run.params.planner) if not f.metadata.get("static")}
    try:
        return planner_from_dict({**current, **values}, run.sim.planner)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def check_out(out: str | Path):
    """The writer name for the file ``out`` by its suffix (:data:`WRITERS`); raises
    ValueError for another suffix, or for ``.mp4`` where matplotlib finds no ffmpeg."""
    from matplotlib import animation

    suffix = Path(out).suffix.lower()
    if suffix not in WRITERS:
        raise ValueError(f"--out {out}: expected a file ending in "
                         f"{' or '.join(WRITERS)}, got {suffix or 'no suffix'!r}")
    if WRITERS[suffix] == "ffmpeg" and not animation.writers.is_available("ffmpeg"):
        raise ValueError(f"--out {out}: writing .mp4 needs ffmpeg, which matplotlib does not "
                         f"find (install it, or write a .gif)")
    return WRITERS[suffix]


def check_request(source: RunSource, scenario: int, fps: int, horizon: float | None):
    """The run's SimConfig for the render (``horizon`` replacing the run's, recording on);
    raises ValueError naming the flag for a scenario outside [0, count), a frame rate outside
    [1, control rate] or a horizon outside its range."""
    count = source.run.scenarios.count
    if not 0 <= scenario < count:
        raise ValueError(f"--scenario {scenario}: the run has {count} scenarios; expected an "
                         f"index in [0, {count - 1}]")
    rate = 1.0 / source.run.params.controller.time_step
    if not 1 <= fps <= rate:
        raise ValueError(f"--fps {fps}: expected an integer in [1, {rate:g}] (the control "
                         f"rate is {rate:g} Hz)")
    sim = source.run.sim
    try:
        return dataclasses.replace(sim, horizon=sim.horizon if horizon is None else horizon,
                                   record=True, remat=False)
    except ConfigError as e:
        raise ConfigError(f"--horizon: {e}") from None


def simulate_scenario(run: RunConfig, index: int, sim):
    """Scenario ``index`` of ``run.scenarios`` simulated alone under ``sim`` (record on):
    (the Scenarios of batch 1, its Trajectory as NumPy arrays without the batch axis)."""
    import jax

    from jaxslide.model.scenarios import generate_scenarios
    from jaxslide.simulate import simulate

    scenarios = generate_scenarios(run.scenarios)
    one = jax.tree_util.tree_map(lambda x: x[index:index + 1], scenarios)
    result = jax.device_get(simulate(run.params, one, sim))
    return one, jax.tree_util.tree_map(lambda x: np.asarray(x[0]), result.trajectory)


def sample_periods(n_periods: int, time_step: float, fps: int) -> np.ndarray:
    """(F,) control-period indices shown at ``fps`` frames per second: the period nearest to
    each frame time k / fps, k = 0, 1, … up to the last recorded period (n_periods - 1)."""
    last = (n_periods - 1) * time_step
    count = math.floor(last * fps + 1e-9) + 1
    periods = np.round(np.arange(count) / (fps * time_step)).astype(int)
    return np.minimum(periods, n_periods - 1)


class Frames(NamedTuple):
    """The animation's data: F frames of one scenario with P pedestrians, in W.

    period: (F,) control-period index of each frame;  time: (F,) [s]
    pose: (F, 3) robot (x, y, θ) [m, m, rad];  velocity: (F, 2) (v, ω) [m/s, rad/s]
    ped_position: (F, P, 2) [m];  ped_force: (F, P) normal contact force f_n [N]
    contact_angle: (F, P) γ in R [rad];  in_contact: (F, P) f_n > :data:`CONTACT_DRAW_FORCE`
    contact_point: (F, P, 2) c(γ) in W [m]
    arrow: (F, P, 2) the drawn force, -f_n n(γ) × :data:`FORCE_ARROW_SCALE` in W, 0 where
        not in contact [m]
    path: (T, 2) the axle midpoint at every control period [m] (frame i draws
        ``path[:period[i] + 1]``)
    """

    period: np.ndarray
    time: np.ndarray
    pose: np.ndarray
    velocity: np.ndarray
    ped_position: np.ndarray
    ped_force: np.ndarray
    contact_angle: np.ndarray
    in_contact: np.ndarray
    contact_point: np.ndarray
    arrow: np.ndarray
    path: np.ndarray


def frame_data(trajectory, time_step: float, fps: int, radius: float, offset: float) -> Frames:
    """:class:`Frames` of one scenario's recorded :class:`~jaxslide.simulate.Trajectory`
    (NumPy, no batch axis) at ``fps``; ``radius`` r_b and ``offset`` l of the bumper [m].

    The contact point is c(γ) = (l + r_b cos γ, r_b sin γ) rotated into W about the axle
    (:func:`jaxslide.geometry.contact_point`), the outward normal n = (cos γ, sin γ) likewise;
    the pedestrian pushes the robot along -n.
    """
    pose = np.asarray(trajectory.pose)
    k = sample_periods(pose.shape[0], time_step, fps)
    p = pose[k]
    theta = p[:, 2:3]  # (F, 1), broadcast over the pedestrians
    gamma = np.asarray(trajectory.contact_angle)[k]
    force = np.asarray(trajectory.ped_force)[k]
    heading = theta + gamma
    normal = np.stack([np.cos(heading), np.sin(heading)], -1)  # (F, P, 2) n in W
    cos, sin = np.cos(theta), np.sin(theta)
    cx, cy = offset + radius * np.cos(gamma), radius * np.sin(gamma)
    point = p[:, None, :2] + np.stack([cos * cx - sin * cy, sin * cx + cos * cy], -1)
    in_contact = force > CONTACT_DRAW_FORCE
    arrow = np.where(in_contact[..., None], -FORCE_ARROW_SCALE * force[..., None] * normal, 0.0)
    return Frames(period=k, time=np.asarray(trajectory.time)[k], pose=p,
                  velocity=np.asarray(trajectory.velocity)[k],
                  ped_position=np.asarray(trajectory.ped_position)[k], ped_force=force,
                  contact_angle=gamma, in_contact=in_contact, contact_point=point,
                  arrow=arrow, path=pose[:, :2])


@dataclasses.dataclass(frozen=True)
class Scene:
    """What every frame shares.

    radius, offset: bumper r_b and its centre's offset l ahead of the axle [m]
    ped_radius: (P,) [m];  attractor: (2,) [m];  force_limit: F_n [N]
    limits: (x_min, x_max, y_min, y_max) of the view [m];  title: the figure's title
    """

    radius: float
    offset: float
    ped_radius: np.ndarray
    attractor: np.ndarray
    force_limit: float
    limits: tuple[float, float, float, float]
    title: str


def check_crop(crop: str) -> str:
    """``crop`` if it is one of :data:`CROPS`, else ValueError naming the flag and the
    choices."""
    if crop not in CROPS:
        raise ValueError(f"--crop {crop}: expected one of {', '.join(CROPS)}")
    return crop


def distance_to_path(points, path) -> np.ndarray:
    """(...,) distance [m] of each of ``points`` (..., 2) to the polyline ``path`` (T, 2)
    (T ≥ 1; one point: the distance to it). Memory: one (points, T) array per call, so the
    caller passes one pedestrian's frames at a time."""
    q = np.asarray(points, float)
    path = np.asarray(path, float)
    flat = q.reshape(-1, 2)
    if len(path) == 1:
        return np.linalg.norm(flat - path[0], axis=-1).reshape(q.shape[:-1])
    a, ab = path[:-1], np.diff(path, axis=0)                          # (S, 2)
    length_sq = np.sum(ab * ab, -1)                                   # (S,)
    rel = flat[:, None, :] - a[None]                                  # (Q, S, 2)
    t = np.clip(np.sum(rel * ab, -1) / np.where(length_sq > 0, length_sq, 1.0), 0.0, 1.0)
    gap = rel - t[..., None] * ab
    return np.sqrt(np.sum(gap * gap, -1).min(1)).reshape(q.shape[:-1])


def scene_of(frames: Frames, radius: float, offset: float, ped_radius, attractor,
             force_limit: float, title: str, crop: str = "full") -> Scene:
    """The :class:`Scene` whose fixed view holds the robot's circle along the whole path and
    every arrow, and, with ``crop="full"``, every pedestrian at every frame and the
    attractor; with ``crop="auto"`` each pedestrian only at the frames where its centre lies
    within :data:`CROP_REACH` of the axle path, and the attractor only if it does (the path
    taken as the polyline through the frames' axle points and the last one). Widened to an
    aspect (height / width) whose height at :data:`VIEW_WIDTH` lies within
    :data:`VIEW_HEIGHTS`."""
    check_crop(crop)
    reach = offset + radius
    ped_radius = np.asarray(ped_radius, float)
    attractor = np.asarray(attractor, float)
    centres = np.asarray(frames.ped_position, float)                  # (F, P, 2)
    shown = np.ones(centres.shape[:2], bool)
    attractor_shown = True
    if crop == "auto":
        last = len(frames.path) - 1
        polyline = frames.path[np.unique(np.append(np.asarray(frames.period), last))]
        shown = np.stack([distance_to_path(centres[:, j], polyline) <= CROP_REACH
                          for j in range(centres.shape[1])], -1)
        attractor_shown = bool(distance_to_path(attractor, polyline) <= CROP_REACH)
    peds = np.broadcast_to(ped_radius[None, :, None], centres.shape)
    boxes = [frames.path - reach, frames.path + reach, (centres - peds)[shown],
             (centres + peds)[shown], (frames.contact_point - frames.arrow).reshape(-1, 2)]
    if attractor_shown:
        boxes.append(attractor[None])
    pts = np.concatenate(boxes, 0)
    lo, hi = pts.min(0) - VIEW_MARGIN, pts.max(0) + VIEW_MARGIN
    # Widen one range, about its middle, to the view's aspect (its height clamped).
    size = hi - lo
    aspect = min(max(VIEW_WIDTH * size[1] / size[0], VIEW_HEIGHTS[0]),
                 VIEW_HEIGHTS[1]) / VIEW_WIDTH
    grow = np.maximum(np.array([size[1] / aspect, size[0] * aspect]) - size, 0.0) / 2
    lo, hi = lo - grow, hi + grow
    return Scene(radius=float(radius), offset=float(offset), ped_radius=ped_radius,
                 attractor=attractor, force_limit=float(force_limit),
                 limits=(float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])), title=title)


#: ``gid`` of the artists :func:`draw_frame` adds per contact (tests count them).
ARROW_GID, CONTACT_POINT_GID = "contact-force", "contact-point"


def _legend(ax, scene: Scene):
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    reference = 25.0 * max(1, round(scene.force_limit / 25.0))  # a round force near F_n
    handles = [
        Patch(facecolor="0.85", edgecolor="0.3", label="robot hull (|γ| > π/2)"),
        Line2D([], [], color="tab:orange", lw=3, label="bumper arc (sensed)"),
        Patch(facecolor="tab:blue", alpha=0.5, edgecolor="tab:blue", label="pedestrian"),
        Line2D([], [], color="k", ls="--", lw=0.8, label="axle path"),
        Line2D([], [], color="tab:green", marker="*", ls="", ms=10, label="attractor"),
        Line2D([], [], color="tab:red", marker="o", ls="", ms=4, label="contact point"),
        Line2D([], [], color="tab:red", lw=2, marker=">", ms=6,
               label=f"f_n on the robot: arrow {reference * FORCE_ARROW_SCALE:.2g} m "
                     f"≙ {reference:g} N"),
    ]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=7,
              borderaxespad=0.0)


def status_lines(frames: Frames, index: int, scene: Scene) -> list[str]:
    """The text box of frame ``index`` (both renderers): t, v and ω, F_c (the summed normal
    contact force) against F_n, and γ of the strongest contact (or that there is none)."""
    force = frames.ped_force[index]
    v, w = frames.velocity[index]
    lines = [f"t = {frames.time[index]:5.2f} s",
             f"v = {v:+.2f} m/s   ω = {w:+.2f} rad/s",
             f"F_c = {force.sum():6.1f} N   (F_n = {scene.force_limit:.1f} N)"]
    if frames.in_contact[index].any():
        gamma = frames.contact_angle[index, int(np.argmax(force))]
        lines.append(f"γ = {gamma:+.2f} rad ({math.degrees(gamma):+.0f}°)"
                     + ("  on the hull" if abs(gamma) > math.pi / 2 else ""))
    else:
        lines.append("γ = –  (no contact)")
    return lines


def draw_frame(ax, frames: Frames, index: int, scene: Scene) -> None:
    """Draw frame ``index`` of ``frames`` on the (cleared) axes ``ax``: see the module
    docstring for what it shows. Each contact's arrow has gid :data:`ARROW_GID` and its
    contact point :data:`CONTACT_POINT_GID`."""
    from matplotlib.patches import Arc, Circle

    ax.clear()
    x, y, theta = frames.pose[index]
    heading = np.array([math.cos(theta), math.sin(theta)])
    centre = np.array([x, y]) + scene.offset * heading
    deg = math.degrees(theta)
    ax.add_patch(Circle(centre, scene.radius, facecolor="0.85", edgecolor="0.3", lw=1.0,
                        zorder=2))
    ax.add_patch(Arc(centre, 2 * scene.radius, 2 * scene.radius, theta1=deg - 90.0,
                     theta2=deg + 90.0, color="tab:orange", lw=3, zorder=3))
    ax.plot([x, x + 0.8 * scene.offset * heading[0]], [y, y + 0.8 * scene.offset * heading[1]],
            color="0.3", lw=1.0, zorder=3)
    ax.plot([x], [y], "o", color="0.3", ms=3, zorder=3)
    path = frames.path[:frames.period[index] + 1]
    ax.plot(path[:, 0], path[:, 1], "k--", lw=0.8, zorder=1)
    ax.plot(*scene.attractor, "*", color="tab:green", ms=12, zorder=1)
    for j, (pos, r) in enumerate(zip(frames.ped_position[index], scene.ped_radius)):
        colour = "tab:blue" if j == 0 else "tab:purple"  # 0: the pedestrian aimed at
        ax.add_patch(Circle(pos, r, facecolor=colour, alpha=0.5, edgecolor=colour, zorder=4))
    for j in np.flatnonzero(frames.in_contact[index]):
        point, arrow = frames.contact_point[index, j], frames.arrow[index, j]
        ax.plot(*point, "o", color="tab:red", ms=4, zorder=5, gid=CONTACT_POINT_GID)
        # The force the pedestrian applies to the robot: the arrow ends at the contact point.
        ax.arrow(*(point - arrow), *arrow, width=0.012, head_width=0.05, head_length=0.05,
                 length_includes_head=True, color="tab:red", zorder=6, gid=ARROW_GID)
    ax.text(1.02, 0.0, "\n".join(status_lines(frames, index, scene)), transform=ax.transAxes,
            ha="left", va="bottom", family="monospace", fontsize=8,
            bbox={"boxstyle": "round", "facecolor": "white", "alpha": 0.85})
    x0, x1, y0, y1 = scene.limits
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x_W [m]")
    ax.set_ylabel("y_W [m]")
    ax.set_title(scene.title, fontsize=8)
    _legend(ax, scene)


def _title(run_dir, index: int, source: RunSource, scenarios) -> str:
    from jaxslide.model.scenarios import BEHAVIOURS, PEDESTRIAN_TYPES

    ctrl = source.run.params.controller
    planner = source.run.sim.planner
    return (f"{run_dir}: scenario {index}, {BEHAVIOURS[int(scenarios.behaviour[0])]} "
            f"{PEDESTRIAN_TYPES[int(scenarios.ped_type[0, 0])]}, "
            f"{float(scenarios.nominal_speed[0]):.2f} m/s, "
            f"γ₀ = {float(scenarios.impact_angle[0]):+.2f} rad\n"
            + ("" if planner == DEFAULT_PLANNER else f"planner {planner}, ")
            + f"{ctrl.kind} ({ctrl.mode}), {source.gains}")


def figure_size(scene: Scene) -> tuple[float, float]:
    """(width, height) of the figure [in]: the view :data:`VIEW_WIDTH` wide and as high as
    the scene's limits (fitted to :data:`VIEW_HEIGHTS` by :func:`scene_of`), the side
    column, and margins. (The
    frames of an .mp4 need even pixel sizes: both are rounded to a multiple of 2 / DPI.)"""
    x0, x1, y0, y1 = scene.limits
    height = VIEW_WIDTH * (y1 - y0) / (x1 - x0)  # within VIEW_HEIGHTS: see scene_of

    def even(inches):
        return 2 * math.ceil(inches * DPI / 2) / DPI
    return even(0.8 + VIEW_WIDTH + SIDE_WIDTH), even(height + 0.55 + 0.6)


def choose_renderer(renderer: str) -> str:
    """The renderer that draws for the ``--renderer`` choice ``renderer`` (one of
    :data:`RENDERERS`): ``topview`` or ``mujoco``. ``auto`` is ``mujoco`` where
    :func:`jaxslide.render_mujoco.gl_unavailable` finds a working GL context, else ``topview``
    with one printed line saying why; ``mujoco`` without one raises ValueError with the
    reason. Any other value raises ValueError naming the choices."""
    if renderer not in RENDERERS:
        raise ValueError(f"--renderer {renderer}: expected one of {', '.join(RENDERERS)}")
    if renderer == "topview":
        return renderer
    from jaxslide.render_mujoco import gl_unavailable

    reason = gl_unavailable()
    if reason is None:
        return "mujoco"
    if renderer == "mujoco":
        raise ValueError(f"--renderer mujoco: MuJoCo's offscreen renderer cannot run here: "
                         f"{reason}. Set MUJOCO_GL to a working backend (egl needs a GPU "
                         f"driver's or Mesa's libEGL, osmesa Mesa's libOSMesa), or use "
                         f"--renderer topview")
    print(f"--renderer auto: {reason}; drawing the top view")
    return "topview"


class Rendered(NamedTuple):
    """What :func:`render` drew: the scene, the frames, the file written and the renderer
    that drew it (``topview`` or ``mujoco``)."""

    scene: Scene
    frames: Frames
    out: Path
    renderer: str


def render(run_dir: str | Path, scenario: int, out: str | Path, fps: int = DEFAULT_FPS,
           horizon: float | None = None, renderer: str = "auto",
           crop: str = DEFAULT_CROP) -> Rendered:
    """Re-simulate scenario ``scenario`` of the run folder ``run_dir`` (``horizon`` [s]
    replacing the run's; None: the run's) and write its animation at ``fps`` frames per
    second to ``out`` (.gif, or .mp4 with ffmpeg), drawn by ``renderer`` (one of
    :data:`RENDERERS`: :func:`choose_renderer`), the top view's limits by ``crop`` (one of
    :data:`CROPS`: :func:`scene_of`; the MuJoCo camera follows the robot either way). Every
    input, and whether the renderer asked for can run, is checked before the simulation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import animation

    writer_name = check_out(out)
    check_crop(crop)
    source = load_run(run_dir)
    sim = check_request(source, scenario, fps, horizon)
    drawer = choose_renderer(renderer)
    run = source.run
    scenarios, trajectory = simulate_scenario(run, scenario, sim)
    geometry = run.params.plant.geometry
    radius, offset = float(geometry.radius), float(geometry.offset)
    time_step = float(run.params.controller.time_step)
    frames = frame_data(trajectory, time_step, fps, radius, offset)
    scene = scene_of(frames, radius, offset, np.asarray(scenarios.ped_radius[0]),
                     np.asarray(scenarios.attractor[0]),
                     float(run.params.controller.sliding.force_limit),
                     _title(run_dir, scenario, source, scenarios), crop=crop)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    writer = animation.writers[writer_name](fps=fps)
    if drawer == "mujoco":
        from jaxslide.model import mjx_backend
        from jaxslide.render_mujoco import MujocoView

        view = MujocoView(mjx_backend.robot_of(run.sim.mjcf), frames, scene, time_step)
        fig, draw, close = view.figure, view.draw, view.close
    else:
        fig, ax = plt.subplots(figsize=figure_size(scene))
        left, bottom, top = 0.8, 0.55, 0.6  # room for the labels and the title [in]
        width, height = fig.get_size_inches()
        fig.subplots_adjust(left=left / width, right=(left + VIEW_WIDTH) / width,
                            bottom=bottom / height, top=1.0 - top / height)

        def draw(i):
            draw_frame(ax, frames, i, scene)

        def close():
            plt.close(fig)
    try:
        with writer.saving(fig, str(out), DPI):
            for i in range(len(frames.period)):
                draw(i)
                writer.grab_frame()
    finally:
        close()
    return Rendered(scene, frames, out, drawer)

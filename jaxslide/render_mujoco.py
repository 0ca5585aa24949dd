"""MuJoCo's offscreen renderer for ``jaxslide render --renderer mujoco|auto``: the frames of
:func:`jaxslide.render.frame_data` drawn as 3-D views of the MJCF model that the MJX backend
integrates, with the same text box and the same matplotlib writers as the top view.

The model is :func:`jaxslide.model.mjx_backend.qolo_mjcf` (Qolo's base box, the bumper
cylinder with the F/T site, each pedestrian a capsule) with visual-only additions made through
``mujoco.MjSpec`` (:func:`render_model`): a floor, a light, the camera :data:`CAMERA` that
follows the base at a fixed world-frame offset looking down at :data:`CAMERA_ELEVATION`, the
attractor as a sphere, the pedestrians' capsules at the scenario's leg radii, colours as in the
top view, and the bumper's cylinder lifted to rest on the floor (the MJCF centres it at the
joint height, half below the floor). All of them have contype = conaffinity = 0: nothing here
collides, and the model is only posed, never stepped.

Each frame: ``qpos`` set joint by joint by name from the frame (:func:`frame_qpos`; joints the
frame does not know, such as a compliant bumper mount's, stay at ``qpos0``), ``mj_forward``,
the scene updated, and each contact's force arrow and contact point appended to the scene as
user geoms (:func:`arrow_segment`: the top view's arrow, ending at the contact point, of
length :data:`jaxslide.render.FORCE_ARROW_SCALE` · f_n, drawn at the height of the bumper's
top face, :func:`bumper_top`), rendered, and shown in a matplotlib figure beside the legend
and the text box of :func:`jaxslide.render.status_lines`.

The renderer is the probe's verdict (:func:`gl_unavailable`) chosen before any simulation by
:func:`jaxslide.render.choose_renderer`.

The GL backend is MuJoCo's ``MUJOCO_GL``, read when ``mujoco`` is first imported; on a machine
without a display (the GPU machines) :func:`select_gl` sets it to ``egl`` if unset.
:func:`gl_unavailable` tells, by creating and using a tiny ``mujoco.Renderer``, whether
rendering works, and if not, why. (An ``AttributeError: 'NoneType' object has no attribute
'eglGetCurrentContext'`` printed at exit is a Renderer that was never closed, collected after
the EGL module was torn down, not a failure to render; every Renderer here is closed.)
"""

from __future__ import annotations

import contextlib
import gc
import math
import os
import sys

import numpy as np

from jaxslide import render as rd

#: The joints a frame sets: the base's, then pedestrian j's (``PED_JOINTS`` formatted with j).
BASE_JOINTS = ("base_x", "base_y", "base_yaw")
PED_JOINTS = ("pedestrian_{}_x", "pedestrian_{}_y")
#: The bodies of the MJCF contract (:mod:`jaxslide.model.mjx_backend`).
BASE_BODY, BUMPER_BODY, PED_BODY = "base", "bumper", "pedestrian_{}"
#: The camera that follows the base (mode "track": a constant offset and orientation in W).
CAMERA = "render_camera"
#: The camera looks down at this angle below the horizontal [deg], from this distance [m] to
#: a point this high above the axle midpoint [m], along the horizontal direction from the
#: robot's start to the attractor turned by :data:`CAMERA_AZIMUTH` [deg] to the left: at 135°
#: the camera stands ahead of the robot and to its right, facing the bumper (from behind, the
#: 0.8 m base box hides the bumper and the contacts).
CAMERA_ELEVATION, CAMERA_DISTANCE, CAMERA_TARGET_HEIGHT, CAMERA_AZIMUTH = 60.0, 3.5, 0.3, 135.0
#: The rendered image [px] (also the model's offscreen buffer).
IMAGE_WIDTH, IMAGE_HEIGHT = 800, 600
#: The probe's image [px]: the smallest render that proves a GL context works.
PROBE_SIZE = 16
#: Width of the force arrow's shaft [m] and radius of the contact point's sphere [m].
ARROW_WIDTH, CONTACT_POINT_RADIUS = 0.04, 0.03
#: Radius of the attractor's sphere [m].
ATTRACTOR_RADIUS = 0.08
#: Colours (RGBA) of the top view's palette (matplotlib's tab: colours).
BASE_RGBA = (0.85, 0.85, 0.85, 1.0)
BUMPER_RGBA = (1.0, 0.50, 0.05, 1.0)
PED_RGBA = ((0.12, 0.47, 0.71, 0.5), (0.58, 0.40, 0.74, 0.5))  # 0: the pedestrian aimed at
ATTRACTOR_RGBA = (0.17, 0.63, 0.17, 1.0)
CONTACT_RGBA = (0.84, 0.15, 0.16, 1.0)
#: The GL backends' names for messages, by ``MUJOCO_GL``.
GL_NAMES = {"egl": "EGL", "osmesa": "OSMesa", "glfw": "GLFW", "glx": "GLFW"}


def select_gl() -> str:
    """The GL backend that ``mujoco.Renderer`` uses (``egl``, ``osmesa``, ``glfw``): the
    ``MUJOCO_GL`` environment variable, set to ``egl`` when unset on a machine without a
    display (``DISPLAY`` unset: GLFW, mujoco's default, needs one).

    ``mujoco`` reads ``MUJOCO_GL`` once, at its first import; where something imported it
    before the variable was set (so that it took its default, GLFW), its GL context class is
    pointed at EGL's here. (Where EGL cannot be imported then, GLFW stays, and
    :func:`gl_unavailable` says that it fails.)
    """
    chosen = os.environ.get("MUJOCO_GL", "").lower().strip()
    if not chosen and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = chosen = "egl"
    if "mujoco" not in sys.modules:
        return chosen or "glfw"
    from mujoco.rendering.classic import gl_context

    context = getattr(gl_context, "GLContext", None)
    if context is None:
        return chosen
    if chosen == "egl" and context.__module__ == "mujoco.glfw":
        with contextlib.suppress(ImportError):  # PyOpenGL already bound to another platform
            from mujoco.egl import GLContext

            gl_context.GLContext = context = GLContext
    return context.__module__.rpartition(".")[2]  # the backend mujoco will use


def _mujoco():
    """``mujoco``, imported after :func:`select_gl` (its GL backend is chosen at import)."""
    select_gl()
    with contextlib.redirect_stdout(None):  # quiet, as in mjx_backend
        import mujoco
    return mujoco


@contextlib.contextmanager
def _quiet_collection():
    """A failed GL context's ``__del__`` raises when collected (its own fields were never
    set); those reports are dropped while inside, and the garbage collected before leaving."""
    hook = sys.unraisablehook
    sys.unraisablehook = lambda report: None
    try:
        yield
    finally:
        gc.collect()
        sys.unraisablehook = hook


def gl_unavailable() -> str | None:
    """None where MuJoCo's offscreen renderer works here, else why not, e.g. ``"no GL backend
    (EGL: AttributeError: ...)"``: a :data:`PROBE_SIZE` image of a one-geom model is
    rendered (creating the ``mujoco.Renderer`` is what fails without a GL context)."""
    try:
        backend = select_gl()
        name = GL_NAMES.get(backend, backend)
        mujoco = _mujoco()
    except Exception as e:  # noqa: BLE001 - an invalid MUJOCO_GL, a broken PyOpenGL
        return f"no GL backend (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}: " \
               f"{type(e).__name__}: {e})"
    with _quiet_collection():
        renderer = None
        try:
            model = mujoco.MjModel.from_xml_string(
                '<mujoco><worldbody><geom size="1"/></worldbody></mujoco>')
            data = mujoco.MjData(model)
            mujoco.mj_forward(model, data)
            renderer = mujoco.Renderer(model, PROBE_SIZE, PROBE_SIZE)
            renderer.update_scene(data)
            image = renderer.render()
            if image.shape != (PROBE_SIZE, PROBE_SIZE, 3):
                return f"no GL backend ({name}: a {image.shape} image for " \
                       f"{PROBE_SIZE}x{PROBE_SIZE})"
        except Exception as e:  # noqa: BLE001 - each GL backend fails its own way
            return f"no GL backend ({name}: {type(e).__name__}: {e})"
        finally:
            if renderer is not None:
                with contextlib.suppress(Exception):
                    renderer.close()
    return None


def camera_frame(azimuth: float, elevation: float, distance: float,
                 target) -> tuple[np.ndarray, np.ndarray]:
    """(pos (3,), xyaxes (2, 3)) of a camera ``distance`` [m] from ``target`` (3,) [m] looking
    along the horizontal direction ``azimuth`` [rad] tilted ``elevation`` [rad] downwards.

    The view direction is f = (cos e cos a, cos e sin a, -sin e); MuJoCo's camera looks along
    its -z with x to the right and y up: x = (sin a, -cos a, 0), z = -f, y = z × x.
    """
    ca, sa, ce, se = math.cos(azimuth), math.sin(azimuth), math.cos(elevation), \
        math.sin(elevation)
    forward = np.array([ce * ca, ce * sa, -se])
    x = np.array([sa, -ca, 0.0])
    y = np.cross(-forward, x)
    return np.asarray(target, float) - distance * forward, np.stack([x, y])


def render_model(robot, ped_radius, attractor, start, timestep: float, width: int = IMAGE_WIDTH,
                 height: int = IMAGE_HEIGHT):
    """The ``mujoco.MjModel`` drawn: :func:`~jaxslide.model.mjx_backend.qolo_mjcf` of ``robot``
    (a :class:`jaxslide.model.mjx_backend.Robot`: Qolo's generated one or the run's MJCF) and
    len(``ped_radius``) pedestrians with the visual additions of the
    module docstring; ``ped_radius`` (P,) leg radii [m], ``attractor`` (2,) [m], ``start`` (3,)
    the robot's start pose (x, y, θ) (the camera's azimuth is taken from it to the attractor),
    ``timestep`` [s] (the MJCF's; unused here: the model is posed, not stepped), the image
    ``width`` × ``height`` [px]."""
    mujoco = _mujoco()
    from jaxslide.model.mjx_backend import qolo_mjcf

    ped_radius = np.asarray(ped_radius, float)
    spec = mujoco.MjSpec.from_string(qolo_mjcf(len(ped_radius), float(timestep), robot))
    spec.visual.global_.offwidth, spec.visual.global_.offheight = int(width), int(height)
    spec.add_texture(name="floor_grid", type=mujoco.mjtTexture.mjTEXTURE_2D,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, width=64, height=64,
                     rgb1=[0.80, 0.80, 0.78], rgb2=[0.70, 0.70, 0.68])
    floor = spec.add_material(name="floor", texrepeat=[1.0, 1.0], texuniform=True)
    floor.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "floor_grid"
    world = spec.worldbody
    visual = {"contype": 0, "conaffinity": 0}
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.0, 0.0, 0.05],
                   material="floor", **visual)
    world.add_light(name="sun", pos=[0.0, 0.0, 6.0], dir=[0.3, 0.2, -1.0],
                    type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, castshadow=True,
                    diffuse=[0.7, 0.7, 0.7])
    world.add_geom(name="attractor", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                   size=[ATTRACTOR_RADIUS, 0.0, 0.0], rgba=ATTRACTOR_RGBA,
                   pos=[float(attractor[0]), float(attractor[1]), ATTRACTOR_RADIUS], **visual)
    for geom in spec.body(BASE_BODY).geoms:
        geom.rgba = BASE_RGBA
    for geom in spec.body(BUMPER_BODY).geoms:
        geom.rgba = BUMPER_RGBA
        if geom.type == mujoco.mjtGeom.mjGEOM_CYLINDER:  # size: radius, half-height
            geom.pos[2] = max(geom.pos[2], geom.size[1])
    for j, r in enumerate(ped_radius):
        for geom in spec.body(PED_BODY.format(j)).geoms:
            geom.rgba = PED_RGBA[min(j, 1)]
            geom.size[0] = float(r)
    start = np.asarray(start, float)
    heading = math.atan2(float(attractor[1]) - start[1], float(attractor[0]) - start[0])
    pos, axes = camera_frame(heading + math.radians(CAMERA_AZIMUTH),
                             math.radians(CAMERA_ELEVATION), CAMERA_DISTANCE,
                             [0.0, 0.0, CAMERA_TARGET_HEIGHT])
    # At qpos0 the base's frame is W's, so this body-frame offset is the world-frame one.
    camera = spec.body(BASE_BODY).add_camera(name=CAMERA, mode=mujoco.mjtCamLight.mjCAMLIGHT_TRACK,
                                             pos=pos, fovy=45.0)
    camera.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
    camera.alt.xyaxes = axes.reshape(-1)
    return spec.compile()


def _qpos_address(model, name: str) -> int:
    try:
        return int(model.joint(name).qposadr[0])
    except KeyError:
        raise ValueError(f"the render model has no joint {name!r} (the MJCF contract of "
                         f"jaxslide.model.mjx_backend)") from None


def frame_qpos(model, frames: rd.Frames, index: int) -> np.ndarray:
    """(nq,) the model's ``qpos`` for frame ``index``: ``qpos0`` with, by joint name, base_x,
    base_y [m] and base_yaw [rad] from ``frames.pose`` and pedestrian_<j>_x, _y [m] from
    ``frames.ped_position``. Any other joint keeps its ``qpos0``."""
    qpos = np.array(model.qpos0, dtype=float)
    for name, value in zip(BASE_JOINTS, frames.pose[index]):
        qpos[_qpos_address(model, name)] = value
    for j, position in enumerate(frames.ped_position[index]):
        for name, value in zip(PED_JOINTS, position):
            qpos[_qpos_address(model, name.format(j))] = value
    return qpos


def arrow_segment(frames: rd.Frames, index: int, pedestrian: int,
                  height: float) -> tuple[np.ndarray, np.ndarray]:
    """(start (3,), end (3,)) [m] of the force arrow of ``pedestrian`` in frame ``index``, at
    ``height`` above the floor: the top view's arrow, ending at the contact point c(γ), from
    c(γ) minus ``frames.arrow`` (-:data:`~jaxslide.render.FORCE_ARROW_SCALE` f_n n(γ))."""
    end = frames.contact_point[index, pedestrian]
    start = end - frames.arrow[index, pedestrian]
    return np.append(start, height), np.append(end, height)


def bumper_top(model, data) -> float:
    """Height [m] of the top face of the bumper body's first geom in the posed ``data`` (its
    centre plus its bounding box's half-height: the bumper only yaws): where the arrows are
    drawn, on the bumper where the pedestrian's leg does not hide them."""
    geom = int(model.body(BUMPER_BODY).geomadr[0])
    return float(data.geom_xpos[geom, 2] + model.geom_aabb[geom, 5])


def _add_geom(mujoco, scene, kind, rgba):
    if scene.ngeom >= scene.maxgeom:
        raise ValueError(f"the MuJoCo scene holds at most {scene.maxgeom} geoms")
    geom = scene.geoms[scene.ngeom]
    mujoco.mjv_initGeom(geom, kind, np.zeros(3), np.zeros(3), np.eye(3).reshape(-1),
                        np.asarray(rgba, np.float32))
    scene.ngeom += 1
    return geom


def add_contacts(scene, frames: rd.Frames, index: int, height: float) -> int:
    """Append to the ``mujoco.MjvScene`` ``scene`` (after ``update_scene``) each contact's
    force arrow (:func:`arrow_segment`) and contact point of frame ``index`` at ``height``
    [m]; returns the number of contacts drawn."""
    mujoco = _mujoco()
    contacts = np.flatnonzero(frames.in_contact[index])
    for j in contacts:
        start, end = arrow_segment(frames, index, int(j), height)
        arrow = _add_geom(mujoco, scene, mujoco.mjtGeom.mjGEOM_ARROW, CONTACT_RGBA)
        mujoco.mjv_connector(arrow, mujoco.mjtGeom.mjGEOM_ARROW, ARROW_WIDTH, start, end)
        point = _add_geom(mujoco, scene, mujoco.mjtGeom.mjGEOM_SPHERE, CONTACT_RGBA)
        point.size[:] = CONTACT_POINT_RADIUS
        point.pos[:] = end
    return len(contacts)


def _legend(ax, scene: rd.Scene):
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    reference = 25.0 * max(1, round(scene.force_limit / 25.0))  # a round force near F_n
    handles = [
        Patch(facecolor=BASE_RGBA, edgecolor="0.3", label="robot base"),
        Patch(facecolor=BUMPER_RGBA, label="bumper (F/T sensor at its centre)"),
        Patch(facecolor=PED_RGBA[0][:3], label="pedestrian aimed at"),
        Patch(facecolor=PED_RGBA[1][:3], label="other pedestrians"),
        Line2D([], [], color=ATTRACTOR_RGBA, marker="o", ls="", ms=7, label="attractor"),
        Line2D([], [], color=CONTACT_RGBA, marker="o", ls="", ms=4, label="contact point"),
        Line2D([], [], color=CONTACT_RGBA, lw=2, marker=">", ms=6,
               label=f"f_n on the robot: arrow {reference * rd.FORCE_ARROW_SCALE:.2g} m "
                     f"≙ {reference:g} N"),
    ]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=7,
              borderaxespad=0.0)


def figure_size(width: int = IMAGE_WIDTH, height: int = IMAGE_HEIGHT) -> tuple[float, float]:
    """(width, height) of the figure [in]: the image at :data:`jaxslide.render.DPI`, the side
    column and margins, each a multiple of 2 / DPI (an .mp4's frames need even pixel sizes)."""
    def even(inches):
        return 2 * math.ceil(inches * rd.DPI / 2) / rd.DPI
    return even(0.2 + width / rd.DPI + rd.SIDE_WIDTH), even(0.2 + height / rd.DPI + 0.6)


class MujocoView:
    """Frames of one scenario drawn by ``mujoco.Renderer`` into a matplotlib figure.

    ``figure`` is the figure the writer grabs; ``draw(i)`` poses the model at frame i and
    redraws the image and the text; ``close()`` frees the GL context. ``robot``: the run's
    robot (:class:`jaxslide.model.mjx_backend.Robot`); ``frames``, ``scene``: :func:`jaxslide.render.frame_data` and
    :func:`jaxslide.render.scene_of`'s; ``timestep`` [s] the control period.
    """

    def __init__(self, robot, frames: rd.Frames, scene: rd.Scene, timestep: float,
                 width: int = IMAGE_WIDTH, height: int = IMAGE_HEIGHT):
        import matplotlib.pyplot as plt

        self._mujoco = mujoco = _mujoco()
        self.frames, self.scene = frames, scene
        self.model = render_model(robot, scene.ped_radius, scene.attractor, frames.pose[0],
                                  timestep, width, height)
        self.data = mujoco.MjData(self.model)
        self.renderer = mujoco.Renderer(self.model, height, width)
        self.figure = plt.figure(figsize=figure_size(width, height))
        w, h = self.figure.get_size_inches()
        self.ax = self.figure.add_axes((0.1 / w, 0.1 / h, width / rd.DPI / w,
                                        height / rd.DPI / h))
        self._image = None

    def render(self, index: int) -> np.ndarray:
        """(height, width, 3) uint8 image of frame ``index``."""
        mujoco, model, data = self._mujoco, self.model, self.data
        data.qpos[:] = frame_qpos(model, self.frames, index)
        mujoco.mj_forward(model, data)
        self.renderer.update_scene(data, camera=CAMERA)
        add_contacts(self.renderer.scene, self.frames, index, bumper_top(model, data))
        return self.renderer.render()

    def draw(self, index: int) -> None:
        """Redraw the figure at frame ``index``: the image, the legend and the text box."""
        image = self.render(index)
        ax = self.ax
        if self._image is None:
            self._image = ax.imshow(image)
            ax.set_axis_off()
            _legend(ax, self.scene)
            self._text = ax.text(1.02, 0.0, "", transform=ax.transAxes, ha="left",
                                 va="bottom", family="monospace", fontsize=8,
                                 bbox={"boxstyle": "round", "facecolor": "white",
                                       "alpha": 0.85})
            self.figure.suptitle(self.scene.title, fontsize=8, y=1.0 - 0.05 /
                                 self.figure.get_size_inches()[1], va="top")
        else:
            self._image.set_data(image)
        self._text.set_text("\n".join(rd.status_lines(self.frames, index, self.scene)))

    def close(self) -> None:
        """Free the renderer's GL context and close the figure."""
        import matplotlib.pyplot as plt

        self.renderer.close()
        plt.close(self.figure)

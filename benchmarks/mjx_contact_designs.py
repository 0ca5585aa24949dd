"""The two robot–pedestrian contact designs for the MuJoCo/MJX backend, measured side by side
(issue 13: "choose, justify in the README with your own measurements"); prints a table and
writes JSON.

A bumper (a vertical capsule of Qolo's bumper radius r_b = 0.33 m on a 45 kg body sliding along
x, driven by a velocity servo with Qolo's 120 N force limit) drives at v into an adult's legs (a
capsule of radius 0.18 m on an 80 kg body held by the planar model's stance spring, 1000 N/m and
800 N·s/m), met 0.1 m off the line of motion as in Experiment A. Two designs:

- ``a_default``, ``a_soft``: MuJoCo's own soft contact between the capsules (default ``solimp``,
  and a softened ramp ``0 0.95 0.05``), MJX with ``opt.iterations = 1`` (what reverse mode
  needs); the force is the constraint force on the pedestrian.
- ``b``: collisions off, jaxslide's smooth contact force (the planar model's: series stiffness of
  the ISO shin 60 kN/m and the padding 4 kN/m, Hunt–Crossley damping, softplus onset) applied as
  generalised forces each step.

For each: the peak contact force over 1 s of impact at 21 speeds from 0.8 to 1.2 m/s, its
forward-mode derivative d peak / dv against central differences (h = 1e-3 m/s) and against the
secant of the sweep, and the throughput of MJX (vmapped over 256 different speeds) and of
MuJoCo's C engine (``mj_step``, one scenario after another, the same force for design b computed
in NumPy each step: what a user without jaxslide writes, Python's per-step cost included) on
this machine.

    python benchmarks/mjx_contact_designs.py [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

#: Physics step [s] (the planar backend's: 5 ms / 4 sub-steps) and steps per impact (1 s).
DT = 0.00125
STEPS = 800
SPEEDS = np.linspace(0.8, 1.2, 21)
FD_STEP = 1e-3  # [m/s]
BATCH = 256
#: Pedestrian 0.8 m ahead and 0.1 m to the side (Experiment A's offset).
PED_X, PED_Y = 0.8, 0.1
BUMPER_RADIUS, LEG_RADIUS = 0.33, 0.18
#: Design b's force (the planar model's ContactModel with the ISO shin): series stiffness
#: [N/m], damping ratio β [s/m], onset width [m].
STIFFNESS = 60e3 * 4e3 / (60e3 + 4e3)
DAMPING_RATIO = 3.0
ONSET_WIDTH = 1e-3
DESIGNS = {"a_default": ("a", "0.9 0.95 0.001 0.5 2"), "a_soft": ("a", "0 0.95 0.05 0.5 1"),
           "b": ("b", "0.9 0.95 0.001 0.5 2")}


def mjcf(design: str, solimp: str) -> str:
    collide = 'contype="1" conaffinity="1"' if design == "a" else 'contype="0" conaffinity="0"'
    return f"""
<mujoco model="contact_design_{design}">
  <option timestep="{DT}" gravity="0 0 0" integrator="Euler"><flag warmstart="disable"/></option>
  <worldbody>
    <body name="robot">
      <joint name="rx" type="slide" axis="1 0 0"/>
      <geom name="bumper" type="capsule" fromto="0 0 0.2 0 0 0.6" size="{BUMPER_RADIUS}" mass="45"
            {collide} solimp="{solimp}" friction="0.3 0.005 0.0001"/>
    </body>
    <body name="ped" pos="{PED_X} {PED_Y} 0">
      <joint name="px" type="slide" axis="1 0 0" stiffness="1000" damping="800"/>
      <joint name="py" type="slide" axis="0 1 0" stiffness="1000" damping="800"/>
      <geom name="leg" type="capsule" fromto="0 0 0.1 0 0 0.7" size="{LEG_RADIUS}" mass="80"
            {collide} solimp="{solimp}" friction="0.3 0.005 0.0001"/>
    </body>
  </worldbody>
  <actuator><velocity joint="rx" kv="675" forcerange="-120 120" forcelimited="true"/></actuator>
</mujoco>"""


def smooth_force(xp, qpos, qvel):
    """Design b's normal force [N] and the unit normal (2,) from the robot to the pedestrian;
    ``xp`` is numpy or jax.numpy (the C baseline computes the same force)."""
    r = xp.stack([PED_X + qpos[1] - qpos[0], PED_Y + qpos[2]])
    dist = xp.sqrt(xp.sum(r * r) + 1e-12)
    n = r / dist
    rate = (qvel[0] - qvel[1]) * n[0] - qvel[2] * n[1]
    softplus = (lambda x: xp.logaddexp(x, 0.0))
    f = (STIFFNESS * ONSET_WIDTH * softplus((BUMPER_RADIUS + LEG_RADIUS - dist) / ONSET_WIDTH)
         * 0.05 * softplus((1.0 + DAMPING_RATIO * rate) / 0.05))
    return f, n


def mjx_peak(mx, design: str):
    from mujoco import mjx

    def peak(v):
        d = mjx.make_data(mx).replace(qvel=jnp.stack([v, 0.0, 0.0]), ctrl=jnp.stack([v]))

        def body(d, _):
            if design == "b":
                f, n = smooth_force(jnp, d.qpos, d.qvel)
                d = mjx.step(mx, d.replace(qfrc_applied=jnp.stack([-f * n[0], f * n[0],
                                                                   f * n[1]])))
                return d, f
            d = mjx.step(mx, d)
            # The force's magnitude with a safe norm (its derivative at zero force is 0, not
            # NaN, which would reach the peak through max's tangent).
            return d, jnp.sqrt(jnp.sum(d.qfrc_constraint[1:3] ** 2) + 1e-12)

        return jax.lax.scan(body, d, None, length=STEPS)[1].max()

    return peak


def c_steps_per_second(model, design: str, runs: int = 8) -> float:
    import mujoco

    data = mujoco.MjData(model)
    start = time.perf_counter()
    for v in np.linspace(SPEEDS[0], SPEEDS[-1], runs):
        mujoco.mj_resetData(model, data)
        data.qvel[0], data.ctrl[0] = v, v
        for _ in range(STEPS):
            if design == "b":
                f, n = smooth_force(np, data.qpos, data.qvel)
                data.qfrc_applied[:] = (-f * n[0], f * n[0], f * n[1])
            mujoco.mj_step(model, data)
    return runs * STEPS / (time.perf_counter() - start)


def measure(name: str) -> dict:
    import mujoco
    from mujoco import mjx

    design, solimp = DESIGNS[name]
    model = mujoco.MjModel.from_xml_string(mjcf(design, solimp))
    model.opt.iterations, model.opt.ls_iterations = 1, 4
    peak = mjx_peak(mjx.put_model(model), design)
    loss, grad = jax.jit(peak), jax.jit(jax.jacfwd(peak))
    values = np.array([float(loss(v)) for v in SPEEDS])
    forward = np.array([float(grad(v)) for v in SPEEDS])
    central = np.array([(float(loss(v + FD_STEP)) - float(loss(v - FD_STEP))) / (2 * FD_STEP)
                        for v in SPEEDS])
    secant = np.gradient(values, SPEEDS)
    batch = jax.jit(jax.vmap(peak))
    speeds = jnp.linspace(SPEEDS[0], SPEEDS[-1], BATCH)
    jax.block_until_ready(batch(speeds))
    start = time.perf_counter()
    jax.block_until_ready(batch(speeds))
    mjx_rate = BATCH * STEPS / (time.perf_counter() - start)
    c_model = mujoco.MjModel.from_xml_string(mjcf(design, solimp))
    scale = np.maximum(np.abs(central), 1e-9)
    return {"design": name, "solimp": solimp, "speeds": SPEEDS.tolist(),
            "peak_force": values.tolist(), "forward_derivative": forward.tolist(),
            "central_difference": central.tolist(), "sweep_secant": secant.tolist(),
            "median_relative_ad_fd": float(np.median(np.abs(forward - central) / scale)),
            "sign_agreement_ad_fd": float(np.mean(np.sign(forward) == np.sign(central))),
            "sign_agreement_ad_secant": float(np.mean(np.sign(forward) == np.sign(secant))),
            "mjx_steps_per_s": mjx_rate, "mjx_batch": BATCH,
            "c_steps_per_s": c_steps_per_second(c_model, design)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args(argv)
    import mujoco

    rows = [measure(name) for name in DESIGNS]
    print(f"{'design':<10} {'peak 0.8→1.2 m/s [N]':>22} {'AD/FD median rel':>17} "
          f"{'sign AD=FD':>10} {'sign AD=secant':>14} {'MJX steps/s':>12} {'C steps/s':>10}")
    for r in rows:
        print(f"{r['design']:<10} {r['peak_force'][0]:>9.0f} → {r['peak_force'][-1]:<10.0f} "
              f"{r['median_relative_ad_fd']:>17.3f} {r['sign_agreement_ad_fd']:>10.2f} "
              f"{r['sign_agreement_ad_secant']:>14.2f} {r['mjx_steps_per_s']:>12.3g} "
              f"{r['c_steps_per_s']:>10.3g}")
    result = {"rows": rows, "steps": STEPS, "dt": DT, "device": jax.devices()[0].device_kind,
              "machine": platform.platform(), "versions": {
                  "python": platform.python_version(), "jax": jax.__version__,
                  "mujoco": mujoco.__version__, "numpy": np.__version__}}
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

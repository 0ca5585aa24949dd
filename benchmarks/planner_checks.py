"""The planners' figures the README quotes, measured (CPU, planar backend): prints them and
writes JSON.

- ``modulated_ds`` against one standing adult 2.2 m ahead, robot at 0.65 m/s: exactly on the
  line (the saddle point of any continuous avoidance field: the distance left to contact where
  the robot stops) and 0.1 m off it (the clearance left while passing, and the time to the
  attractor 4.5 m ahead), 12 s.
- ``vo_assist`` against ``linear_ds`` on the same 32 walking-pedestrian scenarios with two
  bystanders, and on 32 with the adversarial pedestrian (invisible to the assist), 0.65 m/s,
  5 s: runs with contact (peak force > 1 N), contact episodes beyond the first, mean lateral
  deviation.

    python benchmarks/planner_checks.py [--json FILE]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "deploy"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_sim import device_info, versions, write_json  # noqa: E402
from jaxslide.control.modulated_ds import ModulatedDS  # noqa: E402
from jaxslide.control.velocity_obstacle import VOAssist  # noqa: E402
from jaxslide.geometry import QOLO_BUMPER_OFFSET, QOLO_BUMPER_RADIUS  # noqa: E402
from jaxslide.model.scenarios import ScenarioConfig, generate_scenarios  # noqa: E402
from jaxslide.simulate import SimConfig, SimParams, simulate  # noqa: E402

#: Contact counts from this peak force on [N].
CONTACT_FORCE = 1.0
SPEED = 0.65


def standing_person(offsets) -> dict:
    """The modulated DS against one standing adult 2.2 m ahead at lateral ``offsets`` [m]."""
    n = len(offsets)
    sc = generate_scenarios(ScenarioConfig(count=n, seed=3, bystanders=1, speeds=(SPEED,)))
    # Pedestrian 0 far off and hidden, pedestrian 1 the standing person.
    position = jnp.stack([jnp.tile(jnp.array([[-8.0, 8.0]]), (n, 1)),
                          jnp.stack([jnp.full(n, 2.2), jnp.asarray(offsets)], -1)], 1)
    sc = sc.replace(ped_position=position.astype(sc.ped_position.dtype),
                    ped_velocity=jnp.zeros_like(sc.ped_velocity),
                    ped_step=jnp.zeros_like(sc.ped_step),
                    ped_visible=jnp.tile(jnp.array([0.0, 1.0], sc.ped_visible.dtype), (n, 1)),
                    behaviour=jnp.zeros_like(sc.behaviour))
    result = jax.device_get(simulate(SimParams(planner=ModulatedDS()), sc,
                                     SimConfig(planner="modulated_ds", horizon=12.0,
                                               record=True)))
    pose, ped = np.asarray(result.trajectory.pose), np.asarray(result.trajectory.ped_position)
    bumper = pose[..., :2] + QOLO_BUMPER_OFFSET * np.stack([np.cos(pose[..., 2]),
                                                            np.sin(pose[..., 2])], -1)
    gap = (np.linalg.norm(bumper - ped[:, :, 1], axis=-1).min(1) - QOLO_BUMPER_RADIUS
           - np.asarray(sc.ped_radius[:, 1]))
    m = result.metrics
    return {f"offset_{o:g}_m": {"min_gap_to_contact_m": float(g),
                                "reached_goal": bool(np.asarray(m.reached_goal)[i]),
                                "time_to_goal_s": float(np.asarray(m.time_to_goal)[i]),
                                "progress_m": float(np.asarray(m.progress)[i])}
            for i, (o, g) in enumerate(zip(offsets, gap))}


def assist_against_linear(behaviour: str) -> dict:
    sc = generate_scenarios(ScenarioConfig(count=32, seed=0, bystanders=2, speeds=(SPEED,),
                                           behaviours=(behaviour,), behaviour_weights=(1.0,)))
    out = {}
    for name, params in (("linear_ds", SimParams()),
                         ("vo_assist", SimParams(planner=VOAssist()))):
        m = jax.device_get(simulate(params, sc, SimConfig(planner=name, horizon=5.0)).metrics)
        out[name] = {"runs_with_contact": int((np.asarray(m.peak_force) > CONTACT_FORCE).sum()),
                     "runs": 32,
                     "secondary_collisions": float(np.asarray(m.secondary_collisions).sum()),
                     "mean_lateral_deviation_m": float(np.asarray(m.lateral_deviation).mean())}
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path,
                    default=Path(__file__).parent / "results" / "planner_checks_cpu.json")
    args = ap.parse_args(argv)
    report = {"benchmark": "planner_checks",
              "modulated_ds_standing_person": standing_person([0.0, 0.1]),
              "vo_assist_walking": assist_against_linear("walking"),
              "vo_assist_adversarial": assist_against_linear("adversarial"),
              "device": device_info(), "versions": versions()}
    for key in ("modulated_ds_standing_person", "vo_assist_walking", "vo_assist_adversarial"):
        print(key)
        for name, row in report[key].items():
            print(f"  {name}: " + ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else
                                           f"{k} {v}" for k, v in row.items()))
    write_json(args.json, report)
    return report


if __name__ == "__main__":
    main()

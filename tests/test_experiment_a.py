"""Experiment A (SPEC §9) regression: the sliding DS's Table II rows stay inside the
paper's bands.

The criterion is the one the README states for Experiment A ("What matches the paper's
Table II"): at every speed the mean contact force during sliding over the five
repetitions (the row of ``run_paper_speeds``) lies within the paper's mean ± std; and every
run's sliding force stays below the paper's 65 N. The runs are the README's:
``run_paper_speeds`` with five jittered repetitions per speed (the paper's five collisions;
the band is a statement about those five, fewer runs give another mean), seed 0, the
sliding DS with the ideal estimator; only the horizon is shorter (see HORIZON).
"""

import numpy as np

from jaxslide.experiments.paper_speeds import PAPER_SPEEDS, PAPER_TABLE_II, run_paper_speeds
from jaxslide.metrics import MetricConfig
from jaxslide.model.planar import ARC_HALF_WIDTH
from jaxslide.simulate import SimConfig

#: Repetitions per speed and seed of the README's Experiment A table.
REPETITIONS = 5
SEED = 0
#: Contact begins 1 s in (the scenarios' approach time); the slide along the person is
#: longest at the slowest speed. The run is long enough when the bumper arc is free over its
#: last MARGIN: the sliding phase is then complete, and its statistics are those of the
#: README's 10 s runs, at half the simulated time [s].
HORIZON = 5.0
MARGIN = 1.0
#: The paper: "all sliding forces below 65 N" [N].
PAPER_SLIDING_FORCE_MAX = 65.0


def test_table_ii_rows_inside_the_paper_bands():
    rows, results = run_paper_speeds(repetitions=REPETITIONS, seed=SEED,
                                     controllers=("sliding_ds",),
                                     config=SimConfig(horizon=HORIZON), record=True)
    metrics, trajectory = results["sliding_ds"].metrics, results["sliding_ds"].trajectory
    on_arc = np.abs(np.asarray(trajectory.contact_angle)) < float(ARC_HALF_WIDTH)
    arc_force = np.where(on_arc, np.asarray(trajectory.ped_force), 0.0).sum(-1)  # (N, T)
    tail = np.asarray(trajectory.time[0]) > HORIZON - MARGIN
    assert np.all(arc_force[:, tail] <= MetricConfig().contact_force), "slide not over"
    # Every run made contact and settled into F_n ± band, so its mean force is a sliding one
    # (an unsettled run's mean would be over the whole contact, transient included).
    assert np.all(np.asarray(metrics.contacted)) and np.all(np.asarray(metrics.settled))
    assert [r["speed"] for r in rows] == list(PAPER_SPEEDS)
    for row in rows:
        paper_mean, paper_std = PAPER_TABLE_II[row["speed"]]
        assert row["repetitions"] == REPETITIONS
        assert abs(row["mean_force"] - paper_mean) <= paper_std, (
            f"{row['speed']} m/s: sliding force {row['mean_force']:.2f} N outside the paper's "
            f"{paper_mean} ± {paper_std} N")
    assert np.all(np.asarray(metrics.mean_force) < PAPER_SLIDING_FORCE_MAX)

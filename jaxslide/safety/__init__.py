"""Safety evidence for a gain set (issue 18): how often collisions exceed the ISO/TS 15066
limits, with confidence bounds, over many scenarios.

:mod:`jaxslide.safety.stats` is the statistics layer: exact binomial bounds, a streaming
per-group accumulator of the exceedance counts and exposure sums (memory independent of the
number of scenarios), importance-sampling estimates, and the paired difference of two gain
sets on the same scenarios. Host-side NumPy/SciPy: it runs on results, after each chunk's
simulation.
"""

from jaxslide.safety.stats import (EVENTS, QUANTITIES, PairedCounts, SafetyChunk,
                                   SafetyCounts, SafetySpec, clopper_pearson,
                                   paired_difference, scenario_grouping, wilson)

__all__ = ["EVENTS", "QUANTITIES", "PairedCounts", "SafetyChunk", "SafetyCounts",
           "SafetySpec", "clopper_pearson", "paired_difference", "scenario_grouping", "wilson"]

"""Evaluation: fly a policy or a planner on held-out layouts and say how it went.

- `trials`: held-out layouts (`scenario_layouts`) and the batched flights (`run_trials`);
- `outcomes`: the per-trial record (`Rollout`) and the failure classes of the trials that fail;
- `stats`: confidence intervals of rates and of their differences, over trials and over seeds;
- `report`: per-scenario summaries, markdown tables, results.json, and `evaluate`, all of it;
- `planners`: the privileged and the LiDAR-only reference planners, flown by the same harness.

The names below are the package's API (`from mjxnav import evaluation`); the command line is
`python -m mjxnav.evaluate` (`mjxnav.cli.evaluate`).
"""

from mjxnav.evaluation.outcomes import (
                                        FAILURE_CLASSES,
                                        GAP_END_M,
                                        SUCCESS_CLASS,
                                        UNSEEN_NOTE,
                                        Rollout,
                                        classify,
                                        failure_classes,
                                        gap_seen,
)
from mjxnav.evaluation.report import (
                                        evaluate,
                                        failure_table,
                                        markdown_table,
                                        summarize,
                                        write_results,
)
from mjxnav.evaluation.stats import (difference_interval, seed_bootstrap_difference,
                                     seed_difference_interval, seed_interval, wilson_interval)
from mjxnav.evaluation.trials import (
                                        check_trials_fit,
                                        layouts_bytes,
                                        trial_bytes,
                                        Actor,
                                        PolicyActor,
                                        as_actor,
                                        heading_drift_deg,
                                        layout_keys,
                                        moving_env,
                                        rollout_program,
                                        run_trials,
                                        scenario_layouts,
)

__all__ = ["check_trials_fit", "layouts_bytes", "trial_bytes", "FAILURE_CLASSES", "GAP_END_M", "SUCCESS_CLASS", "UNSEEN_NOTE", "Rollout", "classify",
           "failure_classes", "gap_seen", "evaluate", "failure_table", "markdown_table",
           "summarize", "write_results", "difference_interval", "seed_bootstrap_difference",
           "seed_difference_interval", "seed_interval", "wilson_interval", "Actor",
           "PolicyActor", "as_actor", "heading_drift_deg", "layout_keys", "moving_env", "rollout_program", "run_trials",
           "scenario_layouts"]

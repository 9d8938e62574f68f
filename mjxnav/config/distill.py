"""The teacher-student distillation's section (`mjxnav.runs.distill`, `python -m mjxnav.distill`).

Its own module beside `sections` (which holds the training run's sections and is near the
package's module size limit); re-exported from `mjxnav.config` like every other section."""

from __future__ import annotations

from dataclasses import dataclass

from mjxnav.config.validation import validate_distill


@dataclass(frozen=True)
class DistillConfig:
    """DAgger (Ross, Gordon and Bagnell 2011, "A Reduction of Imitation Learning and Structured
    Prediction to No-Regret Online Learning", AISTATS) from the privileged planner into the
    LiDAR-only actor of a preset. Not in the paper, which trains PPO from scratch."""

    iterations: int = 20
    """DAgger iterations: each collects one batch of episodes, then fits the student."""
    episodes_per_iteration: int = 256
    """Fresh training layouts flown per iteration, one episode each, for episode_steps steps."""
    beta_decay: float = 0.5
    """Iteration i flies an episode with the expert's actions with probability beta_decay ** i
    (so beta_0 = 1), with the student's otherwise; 1 is behaviour cloning, 0 pure DAgger after
    iteration 0."""
    student_noise_std: float = 0.0
    """Gaussian noise added to the student's mean action where it flies (before the clip)."""
    dataset_iterations: int = 4
    """The dataset is a ring buffer of the samples of the last this-many iterations."""
    epochs: int = 4
    """Passes over the dataset's alive samples per iteration."""
    minibatch_size: int = 4096
    """Samples per Adam step."""
    learning_rate: float = 1e-3
    """Adam learning rate of the behaviour-cloning fit (constant)."""
    max_grad_norm: float = 1.0
    """Global gradient-norm clip of the fit; 0 turns it off."""
    eval_every: int = 5
    """Evaluate the student on held-out layouts every this many iterations; 0: at the end only."""
    eval_trials: int = 200
    """Trials of each held-out evaluation (of the run's eval_scenario)."""
    eval_seed: int = 12345
    """Seed of the held-out evaluation layouts; must differ from seed."""
    seed: int = 0
    """Seed of the student's initialization, the training layouts and the episodes' expert draws."""

    def __post_init__(self):
        validate_distill(self)

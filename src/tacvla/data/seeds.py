"""Seed ranges that keep demonstrations and evaluation apart.

A demonstration with seed s is recorded from `env.reset(seed=s)`; evaluation resets with
seeds from `EVAL_SEED_START` up. The ranges are disjoint, so no policy is evaluated on an
initial state it was trained on. Held-out demonstrations (recorded like training ones, never
trained on: the benchmark's open-loop fit on unseen data) start at `VALIDATION_SEED_START`,
far above the seeds a training set of any practical size uses. Recipes are chosen on
rollouts from `SELECTION_SEED_START` (learning curves, the diagnosis ladder), so nothing is
ever tuned on the evaluation seeds.
"""

DEMO_SEED_START = 0  # `tacvla collect --seed-start` default
VALIDATION_SEED_START = 500_000  # held-out demonstrations, never trained on
EVAL_SEED_START = 1_000_000  # demonstration seeds must stay below this
SELECTION_SEED_START = 2_000_000  # validation rollouts that choose recipes; never evaluation


def check_demo_seed(seed: int) -> int:
    """`seed` if it is a valid demonstration seed; ValueError otherwise."""
    if not DEMO_SEED_START <= seed < EVAL_SEED_START:
        raise ValueError(
            f"demonstration seed {seed} outside [{DEMO_SEED_START}, {EVAL_SEED_START}): seeds "
            f">= {EVAL_SEED_START} are reserved for evaluation"
        )
    return seed

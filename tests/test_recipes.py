"""`benchmarks/recipes.py`'s rollout variants: each variant of a snapshot has its own
rollout folder and label, the trained sampler keeps the folder name older caches used, and
the executed-steps and committed-prefix variants come from the command line, for every recipe."""

from __future__ import annotations

from pathlib import Path

import pytest

import benchmark_scripts


def test_each_variant_rolls_out_into_its_own_folder():
    recipes = benchmark_scripts.load("recipes")
    args = recipes.Args(stage="eval", recipes=("tacvla",), execute_steps=(1, 2), commit_steps=(5,))
    variants = recipes._variants(args, "tacvla")
    assert variants[0] == recipes.Variant()
    assert [v.execute_steps for v in variants[-3:-1]] == [1, 2]
    assert variants[-1].commit_steps == 5 and variants[-1].execute_steps is None
    run = Path("run")
    folders = [recipes.eval_dir(run, 6000, v) for v in variants]
    assert folders[0] == run / "eval_step006000"  # what caches written before variants hold
    assert len(set(folders)) == len(folders)
    labels = [v.label("tacvla") for v in variants]
    assert len(set(labels)) == len(labels) and labels[-2] == "tacvla (k = 2)"
    assert folders[-1] == run / "eval_step006000_commit5" and labels[-1] == "tacvla (commit 5)"


def test_the_true_pose_counter_experiment_swaps_only_the_env_of_estimated_pose_recipes(tmp_path):
    from tacvla.evaluate.runner import sim_env

    recipes = benchmark_scripts.load("recipes")
    args = recipes.Args(stage="eval", recipes=("estimated_pose",), true_pose=True,
                        data_dir=str(tmp_path))  # fmt: skip
    assert recipes._variants(args, "tacvla") == [recipes.Variant()]  # reads no estimate
    plain, true_pose = recipes._variants(args, "estimated_pose")
    assert recipes.eval_dir(Path("run"), 3000, true_pose).name == "eval_step003000_truepose"
    assert true_pose.label("estimated_pose") == "estimated_pose (true pose)"
    recipe = recipes.RECIPES["estimated_pose"]
    assert recipes._env_factory(args, recipe, true_pose) is sim_env
    assert recipes._env_factory(args, recipe, plain) is not sim_env
    assert recipes._env_factory(args, recipes.RECIPES["tacvla"], plain) is sim_env


def test_a_condition_variant_rolls_the_snapshot_out_under_that_condition(tmp_path):
    recipes = benchmark_scripts.load("recipes")
    args = recipes.Args(stage="eval", recipes=("camera_blank",), conditions=("block_camera",))
    plain, blocked = recipes._variants(args, "camera_blank")
    assert plain == recipes.Variant() and blocked.condition == "block_camera"
    assert recipes.eval_dir(Path("run"), 1500, blocked).name == "eval_step001500_block_camera"
    assert blocked.label("camera_blank") == "camera_blank (block camera)"
    # the camera-dropout recipes differ from the recipe they extend by it alone
    for recipe, base, prob in (
        ("camera_blank", "tacvla", 0.25),
        ("camera_blank_0.1", "tacvla", 0.1),
        ("camera_blank_no_tactile", "no_tactile", 0.25),
        ("camera_blank_no_gating", "no_gating", 0.25),
    ):
        dropout, without = recipes.RECIPES[recipe], recipes.RECIPES[base]
        assert dropout.method == without.method
        assert dropout.overrides == (*without.overrides, f"camera_blank_prob={prob}")
        assert recipes.replace(dropout, overrides=without.overrides, note=without.note) == without


def test_a_run_records_the_demonstrations_it_trained_on_and_the_report_names_them(tmp_path):
    import numpy as np

    from tacvla import keys
    from tacvla.data.collect import SEED_COLUMN
    from tacvla.data.lerobot_v3 import LeRobotV3Writer

    recipes = benchmark_scripts.load("recipes")
    features = {key: {"dtype": "float32", "shape": [2]} for key in (keys.STATE, keys.ACTION)}
    with LeRobotV3Writer(tmp_path / "in_box", keys.FPS, features) as writer:
        for seed in (3, 51, 7):  # a resumed collection that dropped failed attempts
            frame = {keys.STATE: np.zeros(2, np.float32), keys.ACTION: np.ones(2, np.float32)}
            writer.add_frame(frame)
            writer.save_episode("Take it.", extra={SEED_COLUMN: seed})
    record = recipes.dataset_record(tmp_path / "in_box")
    assert record == {"path": str(tmp_path / "in_box"), "episodes": 3, "seeds": [3, 51]}
    cell = recipes.data_cell({"seconds": 1.0, "commit": "c0ffee", "data": record})
    assert cell == f"`{tmp_path / 'in_box'}`, 3 episodes, seeds 3-51"
    with LeRobotV3Writer(tmp_path / "own", keys.FPS, features) as writer:  # no seed column
        writer.add_frame(frame)
        writer.save_episode("Take it.")
    own = recipes.dataset_record(tmp_path / "own")
    assert recipes.data_cell({"data": own}).endswith("1 episodes, seeds not recorded")
    for older in (None, {"seconds": 1.0, "commit": "c0ffee"}):  # runs from before the record
        assert recipes.data_cell(older).startswith("not recorded")


def test_the_report_reads_each_runs_training_seed_from_its_last_checkpoint(tmp_path):
    import json

    recipes = benchmark_scripts.load("recipes")
    run = tmp_path / "tactile_shift" / "press_clip"
    assert recipes.train_seed_cell(run) == "-"  # never trained here
    (run / "checkpoints" / "last").mkdir(parents=True)
    config = {"method": "tacvla", "train": {"seed": 2, "steps": 6000}}
    (run / "checkpoints" / "last" / "config.json").write_text(json.dumps(config))
    assert recipes.train_seed_cell(run) == "2"


@pytest.mark.parametrize(
    "profile_name, pairs",
    [
        ("full_dart_lossless", (("tactile_shift", "tacvla"), ("no_gating_shift", "no_gating"))),
        ("full_lossless_camera_blank", (("camera_blank", "tacvla"),
                                        ("camera_blank_no_tactile", "no_tactile"))),
    ],
)  # fmt: skip
def test_the_recipes_a_profile_was_chosen_on_train_its_family_as_it_does(profile_name, pairs):
    from tacvla.benchmark.profiles import PROFILES

    recipes = benchmark_scripts.load("recipes")
    profile = PROFILES[profile_name]
    for name, method in pairs:
        recipe = recipes.RECIPES[name]
        assert recipe.method == method
        assert recipe.overrides == profile.model_overrides[method]
        assert (recipe.steps, recipe.lr) == (profile.train_steps, profile.learning_rates[method])
        ema = recipes.RECIPES[f"{name}_ema"]  # the same run, its weights averaged
        assert recipes.replace(ema, ema_decay=None, note=recipe.note) == recipe


def test_the_raw_weights_variant_rolls_out_an_ema_runs_final_raw_weights_in_each_condition():
    recipes = benchmark_scripts.load("recipes")
    args = recipes.Args(stage="eval", recipes=("tactile_shift_ema",), raw_weights=True,
                        conditions=("block_camera",))  # fmt: skip
    assert not any(v.raw_weights for v in recipes._variants(args, "tactile_shift"))  # no EMA
    raw = [v for v in recipes._variants(args, "tactile_shift_ema") if v.raw_weights]
    assert [v.condition for v in raw] == ["nominal", "block_camera"]
    folders = [recipes.eval_dir(Path("run"), 6000, v).name for v in raw]
    assert folders == ["eval_step006000_raw", "eval_step006000_raw_block_camera"]
    assert [v.label("r") for v in raw] == ["r (raw weights)", "r (raw weights) (block camera)"]


def test_the_report_gives_the_raw_weights_their_own_row_without_the_averages_fit(tmp_path):
    import json

    recipes = benchmark_scripts.load("recipes")
    run = tmp_path / "cache" / "tactile_shift_ema" / "press_clip"
    (run / "policy").mkdir(parents=True)
    (run / "policy" / "method.json").write_text('{"method": "tacvla"}')
    (run / "checkpoints" / "last").mkdir(parents=True)
    (run / "checkpoints" / "last" / "trainer.json").write_text('{"step": 6000}')
    (run / "fit_step006000.json").write_text('{"frames": 2, "train": 0.25, "held_out": 0.5}')
    for folder, wins in (("eval_step006000", 3), ("eval_step006000_raw", 1)):
        (run / folder).mkdir()
        episode = {"method": "m", "task": "press_clip", "condition": "nominal", "steps": 10,
                   "first_contact_step": None, "gate_open_steps": 0, "wall_s": 0.1}  # fmt: skip
        records = [episode | {"seed": 2_000_000 + i, "success": i < wins} for i in range(4)]
        (run / folder / "episodes.jsonl").write_text("\n".join(map(json.dumps, records)))
    args = recipes.Args(stage="report", recipes=("tactile_shift_ema",), tasks=("press_clip",),
                        cache_dir=str(tmp_path / "cache"), out=str(tmp_path / "out"),
                        raw_weights=True)  # fmt: skip
    recipes.report(args)
    rows = (tmp_path / "out" / "results.md").read_text().splitlines()
    assert "| tactile_shift_ema | press_clip | 6000 | 3/4 75% [30, 95] | 0.25 / 0.50 |" in rows
    assert "| tactile_shift_ema (raw weights) | press_clip | 6000 | 1/4 25% [5, 70] | - |" in rows


def test_the_long_schedule_recipe_is_its_base_run_on_twice_the_steps():
    recipes = benchmark_scripts.load("recipes")
    long, base = recipes.RECIPES["tactile_shift_ema_12k"], recipes.RECIPES["tactile_shift_ema"]
    assert long.steps == 2 * base.steps == 12000
    assert recipes.replace(long, steps=base.steps, note=base.note) == base

"""`benchmarks/phase_fit.py`: a dataset's frames split at each episode's first contact, and
methods compared per phase over the models of several profiles."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from benchmark_scripts import load
from tacvla import keys
from tacvla.contact_rule import SIM_PAD
from tacvla.data.collect import INFO_KEY
from tacvla.data.lerobot_v3 import LeRobotV3Dataset, LeRobotV3Writer

phase_fit = load("phase_fit")

FEATURES = {
    keys.TACTILE: {"dtype": "float32", "shape": list(keys.TACTILE_SHAPE)},
    keys.ACTION: {"dtype": "float32", "shape": [2], "names": None},
}


def _dataset(root: Path, touches: list[list[bool]], rule: bool = True) -> LeRobotV3Dataset:
    # One episode per list; a touching frame presses a 3 x 3 patch (9 taxels at 50 counts).
    info = {INFO_KEY: {"contact_rule": SIM_PAD.as_dict()}} if rule else None
    with LeRobotV3Writer(root, keys.FPS, FEATURES, robot_type="fake", extra_info=info) as w:
        for episode in touches:
            for touching in episode:
                tactile = np.zeros(keys.TACTILE_SHAPE, np.float32)
                tactile[4:7, 2:5] = 50.0 if touching else 0.0
                tactile[0, 0] = 4.0  # below the threshold: never contact alone
                w.add_frame({keys.TACTILE: tactile, keys.ACTION: np.zeros(2, np.float32)})
            w.save_episode("do the thing")
    return LeRobotV3Dataset(root)


def test_the_approach_ends_at_each_episodes_first_contact(tmp_path):
    F, T = False, True
    data = _dataset(tmp_path / "d", [[F, F, T, F, T], [F, F, F], [T, F]])
    rows = phase_fit.phase_rows(data)
    # Episode 0 (rows 0-4) touches first at frame 2; a release afterwards stays "contact".
    # Episode 1 (rows 5-7) never touches: all approach. Episode 2 (rows 8-9) touches at once.
    assert rows == {"approach": [0, 1, 5, 6, 7], "contact": [2, 3, 4, 8, 9]}


def test_a_dataset_without_a_contact_rule_is_refused(tmp_path):
    data = _dataset(tmp_path / "d", [[False, True]], rule=False)
    with pytest.raises(ValueError, match="records no contact rule"):
        phase_fit.phase_rows(data)


def _scores(out: Path, profile: str, method: str, approach: dict[str, float]) -> None:
    for task, score in approach.items():
        path = phase_fit.unit_file(out, profile, method, task)
        path.parent.mkdir(parents=True, exist_ok=True)
        phases = {"approach": {"mean": score}, "contact": {"mean": 0.2}}
        path.write_text(json.dumps({"phases": phases}))


def test_the_report_counts_models_each_method_fits_better(tmp_path):
    out = tmp_path / "out"
    _scores(out, "p1", "tacvla", {"tight_shaft": 0.1, "press_clip": 0.3})
    _scores(out, "p1", "no_tactile", {"tight_shaft": 0.2, "press_clip": 0.2})
    _scores(out, "p2", "tacvla", {"tight_shaft": 0.1, "press_clip": 0.1})
    _scores(out, "p2", "no_tactile", {"tight_shaft": 0.4, "press_clip": 0.2})
    args = phase_fit.Args(
        "report", profiles=("p1", "p2"), out=str(out), methods=("tacvla", "no_tactile"),
        tasks=("tight_shaft", "press_clip"),
    )  # fmt: skip
    text = phase_fit.report(args, phase_fit.read_scores(args))
    assert "| T1 tight shaft | TacVLA | 0.100 / 0.100 | 0.200 / 0.200 |" in text
    # Approach: TacVLA better on 3 of the 4 models, worse on 1; contact: all tied.
    assert "| TacVLA vs pi0.5 (no tactile) | 3 : 1, p = 0.62 | 0 : 0, p = 1 |" in text


def test_a_missing_model_score_names_it(tmp_path):
    args = phase_fit.Args("report", profiles=("p1",), out=str(tmp_path), tasks=("in_box",))
    with pytest.raises(FileNotFoundError, match="p1 tacvla in_box"):
        phase_fit.read_scores(args)

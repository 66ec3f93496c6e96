"""Damaged checkpoints are refused at load with a line naming the file (and the field), and a
model that produces NaN actions is reported as the model's fault, never sent to a robot.

Each case is one of the corruptions the hostile-user trial of issue 11 served or evaluated
as if nothing were wrong."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from tacvla import cli
from tacvla.checkpoint import CONFIG_FILE, MANIFEST_FILE, WEIGHTS_FILE, CheckpointError
from tacvla.config_fields import ConfigError
from tacvla.contact_rule import SIM_PAD
from tacvla.evaluate.rollout import run_episode
from tacvla.interface import NonFiniteActionError
from tacvla.methods import get_method, load_exported
from tacvla.model import build_policy_model, get_config
from tacvla.model.fakes import fake_stats
from tacvla.serve.client import RemotePolicy
from tacvla.serve.server import serve_in_background
from tacvla.serve.testing import EchoPolicy


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    model = build_policy_model(get_config("tiny").reduced(), fake_stats(4, 3))
    return get_method("tacvla").export(model, tmp_path_factory.mktemp("policy") / "policy")


@pytest.fixture
def damaged(exported, tmp_path) -> Path:
    """A fresh copy of the exported policy to damage."""
    return Path(shutil.copytree(exported, tmp_path / "policy"))


def _legacy(folder: Path) -> Path:
    """As written before manifests existed: nothing but the checks on content can refuse it."""
    (folder / MANIFEST_FILE).unlink()
    return folder


def _edit_config(folder: Path, edit) -> Path:
    meta = json.loads((folder / CONFIG_FILE).read_text())
    edit(meta)
    (folder / CONFIG_FILE).write_text(json.dumps(meta))
    return folder


def test_intact_export_verifies_and_loads(exported):
    manifest = json.loads((exported / MANIFEST_FILE).read_text())
    assert {WEIGHTS_FILE, CONFIG_FILE, "method.json"} <= set(manifest["files"])
    load_exported(exported)


def test_flipped_bytes_name_the_file(damaged):
    weights = damaged / WEIGHTS_FILE
    data = bytearray(weights.read_bytes())
    for i in range(len(data) // 2, len(data) // 2 + 2000):  # 2,000 bytes inside the tensors
        data[i] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"model\.safetensors: SHA-256 differs"):
        load_exported(damaged)


def test_truncated_weights_name_the_file(damaged):
    weights = damaged / WEIGHTS_FILE
    weights.write_bytes(weights.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match=r"model\.safetensors: 1000 bytes"):
        load_exported(damaged)
    with pytest.raises(CheckpointError, match="not a readable safetensors file"):
        load_exported(_legacy(damaged))


def test_edited_config_fails_its_hash(damaged):
    _edit_config(damaged, lambda meta: meta["config"].update(action_horizon=-5))
    with pytest.raises(CheckpointError, match=r"config\.json: \d+ bytes, manifest\.json says"):
        load_exported(damaged)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("cameras", "front", r"field cameras: expected a non-empty list of str, got 'front'"),
        ("action_horizon", -5, r"field action_horizon: expected an int >= 1, got -5"),
        ("action_horizon", "ten", r"field action_horizon: expected an int >= 1, got 'ten'"),
        ("num_sampling_steps", 0, r"field num_sampling_steps: expected an int >= 1, got 0"),
        ("tactile_mode", "loud", r"field tactile_mode: expected one of \['gated'"),
        ("tactile", {"num_tokens": 36.5}, r"field tactile.num_tokens: expected an int"),
    ],
)
def test_bad_config_field_is_named(damaged, field, value, message):
    _edit_config(_legacy(damaged), lambda meta: meta["config"].update({field: value}))
    with pytest.raises(ConfigError, match=message) as caught:
        load_exported(damaged)
    assert str(damaged / CONFIG_FILE) in str(caught.value) and "\n" not in str(caught.value)


def test_empty_config_names_the_file(damaged):
    (_legacy(damaged) / CONFIG_FILE).write_text("")
    with pytest.raises(CheckpointError, match=r"config\.json: not valid JSON"):
        load_exported(damaged)


def test_nan_statistics_are_refused_at_load(damaged):
    def poison(meta):
        meta["stats"]["action"]["q01"][1] = float("nan")

    _edit_config(_legacy(damaged), poison)
    with pytest.raises(CheckpointError, match=r"stats\.action\.q01\[1\] is nan"):
        load_exported(damaged)


def test_infinite_weight_is_refused_at_load(damaged):
    weights = damaged / WEIGHTS_FILE
    tensors = load_file(str(weights))
    tensors["time_mlp_out.weight"][0, 0] = float("inf")
    save_file(tensors, str(weights))
    with pytest.raises(CheckpointError, match=r"'time_mlp_out.weight' holds 1 non-finite"):
        load_exported(_legacy(damaged))


def test_checkpoint_without_manifest_loads_with_one_warning(damaged, caplog):
    with caplog.at_level(logging.WARNING, logger="tacvla.checkpoint"):
        load_exported(_legacy(damaged))
        load_exported(damaged)
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 1 and "not verified" in warnings[0]


def test_eval_cli_reports_a_damaged_policy_in_one_line(damaged, tmp_path, capsys):
    (damaged / WEIGHTS_FILE).write_bytes(b"")
    with pytest.raises(SystemExit) as exited:
        cli.main(["eval", str(damaged), "--episodes", "1", "--output-dir", str(tmp_path / "e")])
    assert exited.value.code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "model.safetensors: 0 bytes" in err[0], err


class _NaNPolicy(EchoPolicy):
    """Stands in for a model whose weights went bad after loading (or a diverged run)."""

    def infer(self, observation):
        result = dict(super().infer(observation))
        result["actions"] = np.full_like(result["actions"], np.nan)
        return result


class _StillEnv:
    """An env that never changes; only its first observation matters here."""

    contact_rule = SIM_PAD  # what run_episode reads of a pad without `contact_true`

    def __init__(self, observation):
        self.observation = observation
        self.steps = 0

    def reset(self, seed):
        return self.observation, {"success": False}

    def step(self, action):
        self.steps += 1
        return self.observation, 0.0, False, self.steps >= 5, {"success": False}


def _nan_policy() -> _NaNPolicy:
    return _NaNPolicy(action_horizon=4, state_dim=2, action_dim=3, image_shape=(8, 8, 3))


def test_server_blames_the_model_for_nan_actions():
    policy = _nan_policy()
    with serve_in_background(policy) as background, RemotePolicy(background.url) as remote:
        for _ in range(2):  # the connection stays open after the error
            with pytest.raises(NonFiniteActionError, match="ModelOutputError: the model produced"):
                remote.infer(policy.fake_observation())


def test_eval_counts_nan_actions_as_a_failed_episode_with_a_reason():
    policy = _nan_policy()
    env = _StillEnv(policy.fake_observation())
    fields = run_episode(policy, env, seed=0, execute_steps=2, prompt="echo")
    assert fields["success"] is False and env.steps == 0  # no NaN action reached the env
    assert "non-finite actions (12 of 12" in fields["failure"]

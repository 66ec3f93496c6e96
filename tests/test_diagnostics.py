"""The diagnostic path end to end on the real simulator: a recorded episode carries the
object's pose, a privileged policy trains on it with policy snapshots, and evaluation gives
the policy an environment that observes the pose."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

pytest.importorskip("tacvla.sim")  # sets MUJOCO_GL before mujoco loads

from tacvla import keys
from tacvla.data.collect import CollectConfig, collect
from tacvla.data.dataset import ChunkDataset
from tacvla.evaluate import EvalPlan, PolicySource, evaluate
from tacvla.evaluate.runner import EnvNeeds
from tacvla.methods import get_method, load_exported
from tacvla.train import TrainConfig, train_on_datasets
from tacvla.train.loop import snapshot_dir


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("diag") / "tight_shaft"
    collect(CollectConfig(task="tight_shaft", episodes=1, out=root, image_size=32))
    return root


def test_methods_that_read_no_image_decode_no_video(recorded, monkeypatch):
    # The privileged MLP (and DP3) read no camera: their training data and open-loop fit
    # must not decode the recorded videos (they used to, every frame of both cameras).
    from tacvla.data.lerobot_v3 import LeRobotV3Dataset
    from tacvla.evaluate.open_loop import method_open_loop_fit
    from tacvla.train import load_training_data

    def no_video(*_, **__):
        raise AssertionError("a camera's video was decoded")

    method = get_method("privileged_mlp")
    assert get_method("dp3").data_spec(get_method("dp3").model_config()).cameras == ()
    monkeypatch.setattr(LeRobotV3Dataset, "video", no_video)
    data, _, stats = load_training_data(method, [str(recorded)])
    assert not {keys.image_key(camera) for camera in keys.CAMERAS} & set(data[0])
    model = method.build_model(stats, overrides={"hidden_dim": 16})
    assert method_open_loop_fit(method, model, recorded, frames=4).frames == 4


def test_recorded_pose_is_a_sample_key_on_request(recorded):
    plain = ChunkDataset(recorded, action_horizon=4)
    assert keys.ENVIRONMENT_STATE not in plain[0]
    data = ChunkDataset(recorded, action_horizon=4, include_environment_state=True)
    first, later = data[0][keys.ENVIRONMENT_STATE], data[len(data) - 1][keys.ENVIRONMENT_STATE]
    assert first.shape == (9,) and first.dtype == torch.float32
    # the expert carried the object from its mount into the bowl: the pose moved
    assert float(torch.linalg.norm(later[:3] - first[:3])) > 0.05


def test_privileged_policy_trains_with_snapshots_and_evaluates_with_the_pose(recorded, tmp_path):
    out = tmp_path / "train"
    config = TrainConfig(
        method="privileged_mlp",
        datasets=(str(recorded),),
        output_dir=str(out),
        steps=4,
        batch_size=8,
        warmup_steps=1,
        export_every=2,
        model_override=("hidden_dim=32", "depth=1"),
    )
    train_on_datasets(config)
    _, snapshot = load_exported(out / snapshot_dir(2))
    _, final = load_exported(out / "policy")
    first = snapshot.net[0].weight
    assert not torch.equal(first, final.net[0].weight)  # taken mid-run, not a copy of the end
    source = PolicySource(checkpoint=str(out / "policy"))
    assert source.open()[3] == EnvNeeds(environment_state=True)
    plan = EvalPlan(cells=(("tight_shaft", "nominal"),), seeds=(2_000_000,), max_steps=3,
                    image_size=32)  # fmt: skip
    (record,) = evaluate(source, plan, tmp_path / "eval")
    assert record.steps == 3 and not record.success
    episode = json.loads((tmp_path / "eval" / "episodes.jsonl").read_text())
    assert episode["method"] == "privileged_mlp"


def test_privileged_chunk_policy_reads_the_pose(recorded, tmp_path):
    from tacvla.diagnostics import PrivilegedChunkPolicy, build_privileged_mlp

    data = ChunkDataset(recorded, action_horizon=10, include_environment_state=True)
    torch.manual_seed(0)
    policy = PrivilegedChunkPolicy(build_privileged_mlp("default", data.stats))
    item = data[0]
    frame = {k: item[k].numpy() for k in (keys.STATE, keys.TACTILE, keys.ENVIRONMENT_STATE)}
    chunk = policy.infer(frame)["actions"]
    assert chunk.shape == (10, 7) and np.isfinite(chunk).all()
    moved = {**frame, keys.ENVIRONMENT_STATE: frame[keys.ENVIRONMENT_STATE] + 0.05}
    assert np.abs(policy.infer(moved)["actions"] - chunk).max() > 1e-4
    with pytest.raises(ValueError, match="environment_state"):
        policy.infer({k: v for k, v in frame.items() if k != keys.ENVIRONMENT_STATE})


def test_flow_objective_trains_and_samples_like_tacvla(recorded):
    from tacvla.data.dataset import collate
    from tacvla.diagnostics import build_privileged_mlp

    data = ChunkDataset(recorded, action_horizon=10, include_environment_state=True)
    torch.manual_seed(0)
    model = build_privileged_mlp("default", data.stats, objective="flow", hidden_dim=64)
    batch = collate([data[i] for i in range(16)])

    def loss_at_fixed_noise():  # the flow loss draws noise and time: fix them to compare
        torch.manual_seed(1)
        with torch.no_grad():
            return float(model.compute_loss(batch))

    before = loss_at_fixed_noise()
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(100):
        loss = model.compute_loss(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert loss_at_fixed_noise() < 0.7 * before
    assert not torch.equal(model.sample_actions(batch), model.sample_actions(batch))
    model.config = dataclasses.replace(model.config, sampling_noise_scale=0.0)
    still = model.sample_actions(batch)
    assert still.shape == (16, 10, 7) and torch.equal(still, model.sample_actions(batch))


def test_evaluation_sets_the_flow_noise_a_saved_privileged_policy_starts_from(recorded, tmp_path):
    from tacvla.diagnostics import build_privileged_mlp

    data = ChunkDataset(recorded, action_horizon=10, include_environment_state=True)
    frame = {k: v.numpy() for k, v in data[0].items() if k in (keys.STATE, keys.TACTILE,
             keys.ENVIRONMENT_STATE)}  # fmt: skip
    model = build_privileged_mlp("default", data.stats, objective="flow", hidden_dim=32)
    get_method("privileged_mlp").export(model, tmp_path / "policy")

    def two_chunks(scale):
        policy = PolicySource(checkpoint=str(tmp_path / "policy"), sampling_noise_scale=scale)
        chunk_policy = policy.open()[0]
        return [chunk_policy.infer(frame)["actions"] for _ in range(2)]

    first, second = two_chunks(0.0)
    np.testing.assert_array_equal(first, second)  # from zero noise: deterministic
    first, second = two_chunks(None)  # as trained, from N(0, I)
    assert np.abs(first - second).max() > 1e-4
    mse = build_privileged_mlp("default", data.stats, objective="mse", hidden_dim=32)
    get_method("privileged_mlp").export(mse, tmp_path / "mse")
    with pytest.raises(ValueError, match="'mse' does not sample from flow noise"):
        PolicySource(checkpoint=str(tmp_path / "mse"), sampling_noise_scale=0.0).open()


def test_a_privileged_mlp_reads_only_the_state_values_it_names(recorded, tmp_path):
    from tacvla.diagnostics import PrivilegedChunkPolicy, build_privileged_mlp
    from tacvla.sim import STATE_NAMES

    data = ChunkDataset(recorded, action_horizon=10, include_environment_state=True)
    frame = {k: v.numpy() for k, v in data[0].items() if k in (keys.STATE, keys.TACTILE,
             keys.ENVIRONMENT_STATE)}  # fmt: skip
    names = ["ee_x", "ee_y", "ee_z", "gripper_width"]  # a list, as a JSON override gives it
    model = build_privileged_mlp("default", data.stats, state_names=names, hidden_dim=32)
    get_method("privileged_mlp").export(model, tmp_path / "policy")
    policy = PrivilegedChunkPolicy(get_method("privileged_mlp").load(tmp_path / "policy"))
    chunk = policy.infer(frame)["actions"]

    def moved(name):
        state = frame[keys.STATE].copy()
        state[STATE_NAMES.index(name)] += 0.3
        return policy.infer({**frame, keys.STATE: state})["actions"]

    np.testing.assert_array_equal(moved("ee_rot6d_0"), chunk)  # the hand's rotation: unread
    np.testing.assert_array_equal(moved("joint4"), chunk)
    assert np.abs(moved("ee_z") - chunk).max() > 1e-4
    with pytest.raises(ValueError, match="state_names"):
        build_privileged_mlp("default", data.stats, state_names=["ee_yaw"])


def test_a_two_frame_privileged_mlp_trains_on_histories_and_reads_the_frame_before(
    recorded, tmp_path
):
    out = tmp_path / "train"
    config = TrainConfig(method="privileged_mlp", datasets=(str(recorded),), output_dir=str(out),
                         steps=2, batch_size=4, warmup_steps=1,
                         model_override=("hidden_dim=32", "depth=1", "n_obs_steps=2"))  # fmt: skip
    train_on_datasets(config)
    method, model = load_exported(out / "policy")
    assert method.data_spec(model.config).n_obs_steps == 2
    data = ChunkDataset(recorded, action_horizon=10, include_environment_state=True)
    first, later = (
        {k: data[i][k].numpy() for k in (keys.STATE, keys.TACTILE, keys.ENVIRONMENT_STATE)}
        for i in (0, 30)
    )
    policy = method.wrap(model)
    alone = policy.infer(later)["actions"]  # an episode's first frame: it is its own past
    policy.reset()
    policy.observe(first)
    after_first = policy.infer(later)["actions"]
    assert np.abs(after_first - alone).max() > 1e-5
    policy.reset()
    np.testing.assert_array_equal(policy.infer(later)["actions"], alone)  # reset forgets


def test_dp3_on_the_object_pose_trains_and_reads_the_pose_not_a_cloud(recorded, tmp_path):
    out = tmp_path / "train"
    small = ('unet.down_dims=[16,32]', "unet.step_embed_dim=16", "tactile.channels=4",
             "tactile.feature_dim=8", "noise.inference_steps=2")  # fmt: skip
    config = TrainConfig(method="dp3_privileged", datasets=(str(recorded),), output_dir=str(out),
                         steps=2, batch_size=4, warmup_steps=1, model_override=small)  # fmt: skip
    train_on_datasets(config)
    source = PolicySource(checkpoint=str(out / "policy"))
    policy, method_id, _, needs = source.open()
    assert method_id == "dp3_privileged" and needs == EnvNeeds(environment_state=True)
    data = ChunkDataset(recorded, action_horizon=16, include_environment_state=True)
    frame = {k: data[0][k].numpy() for k in (keys.STATE, keys.TACTILE, keys.ENVIRONMENT_STATE)}
    chunk = policy.infer(frame)["actions"]  # no point cloud asked for
    assert chunk.shape == (16, 7)
    policy.reset()  # the same generator seed: only the pose differs
    moved = {**frame, keys.ENVIRONMENT_STATE: frame[keys.ENVIRONMENT_STATE] + 0.05}
    assert np.abs(policy.infer(moved)["actions"] - chunk).max() > 1e-5
    with pytest.raises(ValueError, match="fixes"):
        get_method("dp3_privileged").model_config(overrides={"scene": "point_cloud"})

import numpy as np
import pytest

from tacvla import keys
from tacvla.contact_rule import SIM_PAD, ContactRule
from tacvla.serve.broker import ActionChunkBroker, ChunkExecution
from tacvla.serve.testing import EchoPolicy

FREE_1 = ChunkExecution(free_steps=1)


def _policy() -> EchoPolicy:
    return EchoPolicy(action_horizon=5, state_dim=2, action_dim=2, image_shape=(4, 4, 3))


def test_executes_k_actions_per_chunk_then_reinfers():
    policy = _policy()
    broker = ActionChunkBroker(policy, execute_steps=3)
    steps = [broker.step(policy.fake_observation(marker=100.0 * t)) for t in range(7)]
    assert policy.calls == 3  # chunks inferred at steps 0, 3, 6
    # the observation is only read when a chunk starts: step t uses chunk (t // 3) * 3
    expected = [100.0 * (t // 3 * 3) + t % 3 for t in range(7)]
    assert [s["action"][0] for s in steps] == expected
    assert [s["chunk_step"] for s in steps] == [0, 1, 2, 0, 1, 2, 0]
    assert steps[0]["action"].shape == (2,) and steps[0]["action"].dtype == np.float32


def test_the_executions_execute_steps_overrides_the_methods_own():
    policy = _policy()
    broker = ActionChunkBroker(policy, 3, execution=ChunkExecution(execute_steps=1))
    steps = [broker.step(policy.fake_observation(float(t))) for t in range(3)]
    assert [s["chunk_step"] for s in steps] == [0, 0, 0] and policy.calls == 3
    with pytest.raises(ValueError, match="execute_steps must be >= 1"):
        ActionChunkBroker(policy, 0, execution=ChunkExecution())
    with pytest.raises(ValueError, match="execute_steps must be >= 1"):
        ActionChunkBroker(policy, 3, execution=ChunkExecution(execute_steps=0))


def test_the_frames_between_inferences_go_to_a_policy_that_keeps_a_history():
    policy = _policy()
    seen = []
    infer = policy.infer
    policy.infer = lambda observation: (
        seen.append(("infer", observation[keys.STATE][0])) or infer(observation)
    )
    policy.observe = lambda observation: seen.append(("observe", observation[keys.STATE][0]))
    broker = ActionChunkBroker(policy, execute_steps=3)
    for t in range(5):
        broker.step(policy.fake_observation(marker=float(t)))
    kinds = ["infer", "observe", "observe", "infer", "observe"]
    assert seen == [(kind, float(t)) for t, kind in enumerate(kinds)]  # every frame, in order


def test_contact_flag_follows_the_chunk_it_came_from():
    policy = _policy()
    broker = ActionChunkBroker(policy, execute_steps=2)
    flags = [broker.step(policy.fake_observation(pressed=t >= 2))["contact"] for t in range(5)]
    assert flags == [False, False, True, True, True]
    assert broker.step(policy.fake_observation(pressed=True))["tactile_activity"] == 9.0


def test_reset_drops_the_current_chunk():
    policy = _policy()
    broker = ActionChunkBroker(policy, execute_steps=5)
    broker.step(policy.fake_observation(1.0))
    broker.reset()
    assert broker.step(policy.fake_observation(50.0))["action"][0] == 50.0
    assert policy.calls == 2


def test_execute_steps_must_fit_the_chunk():
    with pytest.raises(ValueError, match="execute_steps"):
        ActionChunkBroker(_policy(), execute_steps=0)
    policy = _policy()
    with pytest.raises(ValueError, match=r"H >= execute_steps \+ commit_steps = 6"):
        ActionChunkBroker(policy, execute_steps=6).step(policy.fake_observation())
    with pytest.raises(ValueError, match=r"H >= execute_steps \+ commit_steps = 6"):
        ActionChunkBroker(policy, execute_steps=3, commit_steps=3).step(policy.fake_observation())
    with pytest.raises(ValueError, match="commit_steps"):
        ActionChunkBroker(policy, execute_steps=3, commit_steps=-1)


def test_without_commit_steps_no_prefix_is_sent():
    policy = _policy()
    broker = ActionChunkBroker(policy, execute_steps=2)
    sent = []
    infer = policy.infer
    policy.infer = lambda observation: sent.append(dict(observation)) or infer(observation)
    for t in range(5):
        broker.step(policy.fake_observation(float(t)))
    assert len(sent) == 3 and not any(keys.ACTION_PREFIX in o for o in sent)


def test_free_steps_replans_sooner_while_the_pad_feels_nothing():
    policy = _policy()
    broker = ActionChunkBroker(policy, 3, execution=FREE_1, contact_rule=SIM_PAD)
    pressed = [False, False, True, True, True, True, False]
    steps = [broker.step(policy.fake_observation(10.0 * t, p)) for t, p in enumerate(pressed)]
    # free space: a chunk per step; the chunk inferred in contact (step 2) runs 3 actions,
    # and the one inferred at step 5, still in contact, runs on past the release at step 6
    assert [s["chunk_step"] for s in steps] == [0, 0, 0, 1, 2, 0, 1]
    assert [s["action"][0] for s in steps] == [0.0, 10.0, 20.0, 21.0, 22.0, 50.0, 51.0]
    assert policy.calls == 4


def test_free_steps_reads_the_pad_not_the_policys_gate():
    policy = _policy()  # its own rule finds contact in a pressed frame
    never = ContactRule(threshold=1e9, min_count=0)  # a pad rule that never finds contact
    broker = ActionChunkBroker(policy, 3, execution=FREE_1, contact_rule=never)
    for t in range(3):
        assert broker.step(policy.fake_observation(float(t), pressed=True))["chunk_step"] == 0
    assert policy.calls == 3


def test_free_steps_needs_a_contact_rule_a_pad_and_a_chunk_long_enough():
    policy = _policy()
    with pytest.raises(ValueError, match="contact_rule"):
        ActionChunkBroker(policy, 3, execution=FREE_1)
    with pytest.raises(ValueError, match="free_steps must be >= 1"):
        ActionChunkBroker(policy, 3, execution=ChunkExecution(free_steps=0), contact_rule=SIM_PAD)
    broker = ActionChunkBroker(policy, 3, execution=FREE_1, contact_rule=SIM_PAD)
    observation = policy.fake_observation()
    del observation[keys.TACTILE]
    with pytest.raises(ValueError, match=r"has no observation\.tactile"):
        broker.step(observation)
    long = ActionChunkBroker(
        policy, 2, execution=ChunkExecution(free_steps=6), contact_rule=SIM_PAD
    )
    with pytest.raises(ValueError, match=r"max\(execute_steps, free_steps\) \+ commit_steps = 6"):
        long.step(policy.fake_observation())


def test_ensemble_averages_the_free_space_chunks_predictions_for_each_step():
    policy = _policy()  # action[t][0] = marker + t
    execution = ChunkExecution(free_steps=1, ensemble=0.0)
    broker = ActionChunkBroker(policy, 3, execution=execution, contact_rule=SIM_PAD)
    pressed = [False, False, False, True, True, True, False]
    out = [
        broker.step(policy.fake_observation(10.0 * t, p))["action"][0]
        for t, p in enumerate(pressed)
    ]
    # steps 1 and 2: the mean of (0 + 1, 10) and of (0 + 2, 10 + 1, 20); in contact the
    # chunk runs as it is; back in free space the contact chunks are not averaged in
    assert out == pytest.approx([0.0, 5.5, 11.0, 30.0, 31.0, 32.0, 60.0])
    assert policy.calls == 5


def test_ensemble_weights_favour_the_oldest_chunk_and_keep_at_most_h():
    policy = _policy()  # H = 5
    execution = ChunkExecution(free_steps=1, ensemble=50.0)
    broker = ActionChunkBroker(policy, 3, execution=execution, contact_rule=SIM_PAD)
    out = [broker.step(policy.fake_observation(10.0 * t))["action"][0] for t in range(7)]
    # the oldest chunk still covering the step dominates: chunk 0 until its 5 actions run
    # out, then chunk 1 (its index 4 at step 5), then chunk 2
    assert out == pytest.approx([0.0, 1.0, 2.0, 3.0, 4.0, 14.0, 24.0])


def test_with_execute_steps_1_the_ensemble_runs_in_contact_too():
    policy = _policy()
    broker = ActionChunkBroker(policy, 1, execution=ChunkExecution(ensemble=0.0))  # no pad rule
    pressed = [False, True, True]
    out = [
        broker.step(policy.fake_observation(10.0 * t, p))["action"][0]
        for t, p in enumerate(pressed)
    ]
    assert out == pytest.approx([0.0, 5.5, 11.0])


def test_fresh_dims_come_from_the_newest_chunk_the_rest_from_the_ensemble():
    policy = _policy()  # action[t] = (marker + t, marker + t)
    execution = ChunkExecution(ensemble=0.0, fresh_dims=(1,))
    broker = ActionChunkBroker(policy, 1, execution=execution)
    out = [broker.step(policy.fake_observation(10.0 * t))["action"] for t in range(2)]
    assert out[1].tolist() == pytest.approx([5.5, 10.0])  # mean of (1, 10); newest: 10
    with pytest.raises(ValueError, match="set ensemble"):
        ActionChunkBroker(policy, 1, execution=ChunkExecution(fresh_dims=(1,)))


def test_ensemble_needs_free_steps_1_and_no_commit_steps():
    for commit_steps, options in (
        (0, {"free_steps": 2}),
        (1, {"free_steps": 1}),
        (0, {"free_steps": 1, "ensemble": -1.0}),
    ):
        execution = ChunkExecution(**{"ensemble": 0.01, **options})
        with pytest.raises(ValueError, match="ensemble needs free_steps=1"):
            ActionChunkBroker(_policy(), 3, commit_steps, execution, SIM_PAD)
    with pytest.raises(ValueError, match="ensemble needs"):  # runs 2 actions of every chunk
        ActionChunkBroker(_policy(), 2, execution=ChunkExecution(ensemble=0.01))


def test_the_median_ensemble_hands_out_one_of_the_chunks_predictions():
    # three chunks disagree on step 2: 10 + 2, 20 + 1 and 30 (action[t][0] = marker + t);
    # dimension 1 of the first chunk is far off (an open hand among closed ones, say)
    policy = _policy()
    markers = [10.0, 20.0, 30.0]
    observations = [policy.fake_observation(m) for m in markers]
    infer = policy.infer

    def outlier_first(observation):
        chunk = infer(observation)
        if observation[keys.STATE][0] == markers[0]:
            chunk["actions"] = chunk["actions"].copy()
            chunk["actions"][:, 1] = -100.0
        return chunk

    policy.infer = outlier_first
    out = {}
    for statistic in ("mean", "median"):
        broker = ActionChunkBroker(
            policy, 1, execution=ChunkExecution(ensemble=0.0, statistic=statistic)
        )
        out[statistic] = [broker.step(o)["action"] for o in observations][-1]
    assert out["mean"].tolist() == pytest.approx([21.0, (-100.0 + 21.0 + 30.0) / 3])
    assert out["median"].tolist() == pytest.approx([21.0, 21.0])  # the middle chunk's own
    # the weights decide between two values: the oldest weighs most under a decay
    broker = ActionChunkBroker(
        policy, 1, execution=ChunkExecution(ensemble=5.0, statistic="median")
    )
    assert [broker.step(o)["action"][0] for o in observations][-1] == pytest.approx(12.0)
    with pytest.raises(ValueError, match="set ensemble"):
        ActionChunkBroker(policy, 1, execution=ChunkExecution(statistic="median"))
    with pytest.raises(ValueError, match="'mean' or 'median'"):
        ActionChunkBroker(policy, 1, execution=ChunkExecution(ensemble=0.0, statistic="mode"))


def test_a_window_keeps_only_the_newest_chunks_in_the_ensemble():
    policy = _policy()  # H = 5, action[t][0] = marker + t
    execution = ChunkExecution(execute_steps=1, ensemble=0.0, window=2)
    broker = ActionChunkBroker(policy, 1, execution=execution)
    out = [broker.step(policy.fake_observation(10.0 * t))["action"][0] for t in range(4)]
    # step 3 averages the chunks of steps 2 and 3 alone (20 + 1 and 30), not those of 0 and 1
    assert out == pytest.approx([0.0, 5.5, 15.5, 25.5])
    with pytest.raises(ValueError, match="window must be >= 1"):
        ActionChunkBroker(policy, 1, execution=ChunkExecution(ensemble=0.0, window=0))
    with pytest.raises(ValueError, match="set ensemble"):
        ActionChunkBroker(policy, 1, execution=ChunkExecution(window=3))

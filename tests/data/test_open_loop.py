"""The open-loop fit scores a policy's chunks against the recorded actions (synthetic data:
state = (episode, frame, 7, frame / 10), action = (episode, frame, -frame))."""

import numpy as np
import pytest
from conftest import write_synthetic

from tacvla import keys
from tacvla.evaluate.open_loop import open_loop_fit

HORIZON = 4


def _recorded_chunk(state: np.ndarray, shift: int = 0) -> np.ndarray:
    # The synthetic actions from frame t on, read back from the state (not clipped at the end:
    # the fit compares only steps inside the episode).
    episode, frame = state[0], state[1] + shift
    steps = frame + np.arange(HORIZON, dtype=np.float32)
    return np.stack([np.full(HORIZON, episode), steps, -steps], axis=1)


class StatePolicy:
    """Predicts the recorded actions from the state, `shift` frames late."""

    def __init__(self, shift: int = 0):
        self.shift = shift

    def reset(self):
        pass

    def infer(self, observation):
        return {"actions": _recorded_chunk(observation[keys.STATE], self.shift)}


class HistoryPolicy(StatePolicy):
    """Keeps the frames passed to `observe`; predicts from the newest one."""

    def reset(self):
        self.history = []

    def observe(self, observation):
        self.history.append(observation[keys.STATE][1])

    def infer(self, observation):
        assert self.history and observation[keys.STATE][1] - self.history[-1] in (0, 1)
        return super().infer(observation)


def _fit(policy, root, **kwargs):
    options = dict(n_obs_steps=1, action_horizon=HORIZON, execute_steps=2, progress=False)
    return open_loop_fit(policy, root, **{**options, **kwargs})


def test_an_exact_policy_scores_zero_and_a_late_one_does_not(tmp_path):
    write_synthetic(tmp_path / "data", [6, 9, 7])
    exact = _fit(StatePolicy(), tmp_path / "data", frames=12)
    assert exact.frames == 12 and exact.execute_steps == 2
    assert exact.relative_mse == (0.0, 0.0, 0.0)
    late = _fit(StatePolicy(shift=2), tmp_path / "data", frames=12)
    assert late.relative_mse[0] == 0.0  # the episode id is still right
    assert late.relative_mse[1] > 0.1 and late.relative_mse[2] > 0.1
    assert late.mean == pytest.approx(np.mean(late.relative_mse))


def test_a_constant_action_dim_has_no_score(tmp_path):
    write_synthetic(tmp_path / "data", [10])  # one episode: action[0] is always 0
    fit = _fit(StatePolicy(shift=1), tmp_path / "data", frames=50)
    assert fit.frames == 10  # capped at the frames the dataset has
    assert fit.relative_mse[0] is None and fit.relative_mse[1] > 0


def test_history_policies_see_the_previous_frame_first(tmp_path):
    write_synthetic(tmp_path / "data", [6, 9])
    fit = _fit(HistoryPolicy(), tmp_path / "data", n_obs_steps=2, frames=10)
    assert fit.relative_mse == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="observe"):
        _fit(StatePolicy(), tmp_path / "data", n_obs_steps=2)
    with pytest.raises(ValueError, match="execute_steps"):
        _fit(StatePolicy(), tmp_path / "data", execute_steps=HORIZON + 1)


class LateFromPolicy(StatePolicy):
    """Exact before frame `late_from` of each episode, two frames late from there on."""

    def __init__(self, late_from: int):
        super().__init__()
        self.late_from = late_from

    def infer(self, observation):
        state = observation[keys.STATE]
        return {"actions": _recorded_chunk(state, 2 if state[1] >= self.late_from else 0)}


def test_rows_score_exactly_the_samples_asked_for(tmp_path):
    write_synthetic(tmp_path / "data", [6, 9])  # rows 0-5: episode 0; rows 6-14: episode 1
    policy = LateFromPolicy(late_from=3)
    early = _fit(policy, tmp_path / "data", rows=[0, 1, 2, 6, 7, 8])
    assert early.frames == 6 and early.relative_mse == (0.0, 0.0, 0.0)
    late = _fit(policy, tmp_path / "data", rows=[3, 4, 9, 10, 11])
    assert late.frames == 5 and late.relative_mse[1] > 0.1
    for bad in ([], [15], [-1]):
        with pytest.raises(ValueError, match="subset of the 15 samples"):
            _fit(policy, tmp_path / "data", rows=bad)

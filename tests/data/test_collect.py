"""`tacvla collect` against a small fake simulator with the real one's API."""

import errno
import json
import subprocess
from types import SimpleNamespace

import numpy as np
import pytest

from tacvla import keys
from tacvla.contact_rule import ContactRule
from tacvla.data.collect import (
    DISTURBED_COLUMN,
    SEED_COLUMN,
    CollectConfig,
    collect,
    disk_full_message,
    recorded_contact_rule,
)
from tacvla.data.lerobot_v3 import DECODE_CACHE_DIR, INFO_PATH, LeRobotV3Dataset
from tacvla.data.seeds import EVAL_SEED_START

PROMPT = "Disassemble the object from the shaft and place it in the bowl."


class FakeEnv:
    """Episodes of 3-5 steps; the expert fails on seeds with seed % 4 == 2. From step 2 on
    the object is in the hand. `executed` keeps every action stepped."""

    action_space = SimpleNamespace(shape=(7,), low=np.full(7, -50.0), high=np.full(7, 50.0))
    contact_rule = ContactRule(7.0, 1)  # a pad of its own: collect records whatever it has

    def __init__(self, image_size, point_cloud):
        self.image_size, self.point_cloud = image_size, point_cloud
        self.unwrapped = self
        self.executed = []

    def object_in_hand(self):
        return self.t >= 2

    def _observation(self):
        size = self.image_size
        obs = {
            keys.FRONT_IMAGE: np.full((size, size, 3), 10 * self.t, np.uint8),
            keys.WRIST_IMAGE: np.full((size, size, 3), 200 - 10 * self.t, np.uint8),
            keys.STATE: np.array([self.seed, self.t, 0.5], np.float32),
            keys.TACTILE: np.full(keys.TACTILE_SHAPE, self.t, np.float32),
            keys.PROMPT: PROMPT,
        }
        if self.point_cloud:
            obs[keys.POINT_CLOUD] = np.full((8, 3), self.seed, np.float32)
        return obs

    def reset(self, seed=None):
        self.seed, self.t = seed, 0
        self.length = 3 + seed % 3
        return self._observation(), {}

    def step(self, action):
        self.executed.append(np.array(action))
        self.t += 1
        done = self.t >= self.length
        info = {"success": done and self.seed % 4 != 2}
        return self._observation(), 0.0, done and info["success"], done, info


class FakeExpert:
    """Its moves are free-space ones except at step 1, where it closes in on the object."""

    def reset(self, seed=None):
        self.seed, self.free_motion, self.closing_in = seed, True, False

    def act(self, obs):
        self.free_motion = obs[keys.STATE][1] != 1
        self.closing_in = obs[keys.STATE][1] == 1
        return np.array([self.seed, obs[keys.STATE][1], 0, 0, 0, 0, 1], np.float32)


def _fake_sim(envs=None):
    def make_env(task, image_size, point_cloud, privileged, position_steps="target"):
        env = FakeEnv(image_size, point_cloud)
        if envs is not None:
            envs.append(env)
        return env

    return SimpleNamespace(**{**vars(FAKE_SIM), "make_env": make_env})


FAKE_SIM = SimpleNamespace(
    TASKS={"tight_shaft": SimpleNamespace(prompt=PROMPT)},
    make_env=lambda task, image_size, point_cloud, privileged, position_steps="target": FakeEnv(
        image_size, point_cloud
    ),
    make_demonstrator=lambda env: FakeExpert(),
    STATE_NAMES=("seed", "t", "half"),
    ACTION_NAMES=tuple(f"a{i}" for i in range(7)),
)


def _config(out, episodes, **overrides):
    return CollectConfig(task="tight_shaft", episodes=episodes, out=out, image_size=16, **overrides)


def test_records_successes_only_with_their_seeds(tmp_path):
    report = collect(_config(tmp_path / "ds", 4, seed_start=1), sim=FAKE_SIM)
    # seeds 1, 2 (fails), 3, 4, 5
    assert (report.saved, report.failed, report.next_seed) == (4, 1, 6)
    dataset = LeRobotV3Dataset(tmp_path / "ds")
    assert [ep[SEED_COLUMN] for ep in dataset.episodes] == [1, 3, 4, 5]
    assert [ep["length"] for ep in dataset.episodes] == [4, 3, 4, 5]
    assert dataset.tasks == [PROMPT] and dataset.info["robot_type"] == "panda"
    assert dataset.features[keys.STATE]["names"] == ["seed", "t", "half"]
    episode = dataset.episode(1)
    # frame t holds the observation at t and the action taken from it
    np.testing.assert_array_equal(episode[keys.STATE][:, 1], np.arange(3))
    np.testing.assert_array_equal(episode[keys.ACTION][:, 1], np.arange(3))
    assert set(episode[keys.ACTION][:, 0]) == {3}


def test_resumed_run_equals_uninterrupted_run(tmp_path):
    collect(_config(tmp_path / "whole", 5, point_cloud=True), sim=FAKE_SIM)
    collect(_config(tmp_path / "resumed", 2, point_cloud=True), sim=FAKE_SIM)
    report = collect(_config(tmp_path / "resumed", 5, point_cloud=True), sim=FAKE_SIM)
    assert report.saved == 3
    whole, resumed = LeRobotV3Dataset(tmp_path / "whole"), LeRobotV3Dataset(tmp_path / "resumed")
    assert [ep[SEED_COLUMN] for ep in whole.episodes] == [
        ep[SEED_COLUMN] for ep in resumed.episodes
    ]
    for key, values in whole.frames().items():
        np.testing.assert_array_equal(values, resumed.frames()[key], err_msg=key)
    assert collect(_config(tmp_path / "resumed", 5, point_cloud=True), sim=FAKE_SIM).saved == 0


def test_the_pads_contact_rule_is_recorded_in_info_json(tmp_path):
    collect(_config(tmp_path / "ds", 1), sim=FAKE_SIM)
    info = json.loads((tmp_path / "ds" / INFO_PATH).read_text())
    assert info["tacvla"] == {"contact_rule": {"threshold": 7.0, "min_count": 1}}
    assert recorded_contact_rule(info) == FakeEnv.contact_rule
    # a dataset recorded before the rule was written gets it when resumed ...
    del info["tacvla"]
    (tmp_path / "ds" / INFO_PATH).write_text(json.dumps(info))
    assert recorded_contact_rule(info) is None
    collect(_config(tmp_path / "ds", 2), sim=FAKE_SIM)
    assert recorded_contact_rule(LeRobotV3Dataset(tmp_path / "ds").info) == FakeEnv.contact_rule
    # ... but one recorded with another pad's rule is not extended
    info["tacvla"] = {"contact_rule": {"threshold": 20.0, "min_count": 3}}
    (tmp_path / "ds" / INFO_PATH).write_text(json.dumps(info))
    with pytest.raises(ValueError, match="record into another folder"):
        collect(_config(tmp_path / "ds", 3), sim=FAKE_SIM)


def test_seeds_stay_below_the_evaluation_range(tmp_path):
    with pytest.raises(ValueError, match="reserved for evaluation"):
        collect(_config(tmp_path / "ds", 1, seed_start=EVAL_SEED_START), sim=FAKE_SIM)


def test_gives_up_when_the_expert_keeps_failing(tmp_path):
    # seeds 3, 4, 5 succeed, 6 fails: with max_failures=1 that is the end
    with pytest.raises(RuntimeError, match="failed 1 times"):
        collect(_config(tmp_path / "ds", 5, seed_start=3, max_failures=1), sim=FAKE_SIM)
    assert LeRobotV3Dataset(tmp_path / "ds").num_episodes == 3  # seeds 3, 4, 5


def test_perturbed_collection_records_the_experts_actions_and_says_so(tmp_path):
    envs = []
    collect(_config(tmp_path / "ds", 2, perturb_std=0.5), _fake_sim(envs))
    dataset = LeRobotV3Dataset(tmp_path / "ds")
    recorded = np.concatenate([dataset.episode(i)[keys.ACTION] for i in range(2)])
    executed = np.stack(envs[0].executed)[: len(recorded)]  # seeds 0 and 1 both succeed
    steps = np.concatenate([np.arange(3), np.arange(4)])  # seed 0: 3 steps, seed 1: 4
    # The expert's actions are recorded (its first entry is the seed, its second the step)...
    np.testing.assert_array_equal(recorded[:, 1], steps)
    # ...and the executed ones differ in position only, and only during free-space moves
    # (not step 1) while nothing is held (steps 0 and 1).
    free = steps == 0
    assert np.all(np.abs(executed[free, :3] - recorded[free, :3]) > 0)
    np.testing.assert_array_equal(executed[free, 3:], recorded[free, 3:])
    np.testing.assert_array_equal(executed[~free], recorded[~free])
    info = json.loads((tmp_path / "ds" / INFO_PATH).read_text())
    assert info["tacvla"]["executed_action_noise_std"] == 0.5
    with pytest.raises(ValueError, match=r"recorded with --perturb-std 0\.5, not 0\.0"):
        collect(_config(tmp_path / "ds", 3), FAKE_SIM)
    plain = tmp_path / "plain"
    collect(_config(plain, 1), _fake_sim(envs))
    np.testing.assert_array_equal(
        np.stack(envs[1].executed), LeRobotV3Dataset(plain).episode(0)[keys.ACTION]
    )
    assert "executed_action_noise_std" not in json.loads((plain / INFO_PATH).read_text())["tacvla"]


def test_grasp_perturbation_moves_only_the_closing_in_and_says_so(tmp_path):
    envs = []
    collect(_config(tmp_path / "ds", 2, grasp_perturb_std=0.5), _fake_sim(envs))
    dataset = LeRobotV3Dataset(tmp_path / "ds")
    recorded = np.concatenate([dataset.episode(i)[keys.ACTION] for i in range(2)])
    executed = np.stack(envs[0].executed)[: len(recorded)]
    steps = np.concatenate([np.arange(3), np.arange(4)])
    np.testing.assert_array_equal(recorded[:, 1], steps)  # the expert's actions are recorded
    # step 1 closes in with nothing held: only its position moves; free space (step 0) and
    # the held steps do not
    closing = steps == 1
    assert np.all(np.abs(executed[closing, :3] - recorded[closing, :3]) > 0)
    np.testing.assert_array_equal(executed[closing, 3:], recorded[closing, 3:])
    np.testing.assert_array_equal(executed[~closing], recorded[~closing])
    info = json.loads((tmp_path / "ds" / INFO_PATH).read_text())["tacvla"]
    assert info["grasp_action_noise_std"] == 0.5 and "executed_action_noise_std" not in info
    with pytest.raises(ValueError, match=r"recorded with --grasp-perturb-std 0\.5, not 0\.0"):
        collect(_config(tmp_path / "ds", 3), FAKE_SIM)
    with pytest.raises(ValueError, match="grasp_perturb_std: expected >= 0"):
        collect(_config(tmp_path / "bad", 1, grasp_perturb_std=-0.1), FAKE_SIM)


class TexturedEnv(FakeEnv):
    """FakeEnv whose front camera shows coloured noise, fixed per (seed, step): edges in
    every channel, as a rendered object has, which 4:2:0 colour cannot keep."""

    def _observation(self):
        obs = super()._observation()
        rng = np.random.default_rng([self.seed, self.t])
        obs[keys.FRONT_IMAGE] = rng.integers(0, 256, obs[keys.FRONT_IMAGE].shape, np.uint8)
        return obs


def test_lossless_collection_stores_the_rendered_frames_exactly(tmp_path):
    def make_env(task, image_size, point_cloud, privileged, position_steps="target"):
        return TexturedEnv(image_size, point_cloud)

    sim = SimpleNamespace(**{**vars(FAKE_SIM), "make_env": make_env})
    for lossless in (False, True):
        out = tmp_path / f"lossless_{lossless}"
        collect(_config(out, 1, lossless_video=lossless), sim)
        dataset = LeRobotV3Dataset(out)
        seed, length = dataset.episodes[0][SEED_COLUMN], dataset.episodes[0]["length"]
        env = TexturedEnv(16, False)
        env.reset(seed=seed)
        rendered = []
        for _ in range(length):
            rendered.append(env._observation()[keys.FRONT_IMAGE])
            env.t += 1
        decoded = dataset.episode(0)[keys.FRONT_IMAGE]
        gap = np.abs(decoded.astype(int) - np.stack(rendered)).max()
        assert (gap == 0) == lossless, f"lossless={lossless}: largest pixel gap {gap}"
        info = json.loads((out / INFO_PATH).read_text())["tacvla"]
        assert info.get("lossless_video", False) == lossless
    # A dataset holds one kind of frames: resuming with the other setting is refused.
    with pytest.raises(ValueError, match=r"recorded with --lossless-video True, not False"):
        collect(_config(tmp_path / "lossless_True", 2), sim)


class DisturbableEnv(FakeEnv):
    """FakeEnv built for a condition: under the human disturbance its episodes run two steps
    longer (the re-grasp) and say they were disturbed."""

    def __init__(self, image_size, point_cloud, condition):
        super().__init__(image_size, point_cloud)
        self.condition = condition

    def reset(self, seed=None):
        observation, info = super().reset(seed)
        self.disturbed = self.condition == "human_disturbance"
        self.length += 2 * self.disturbed
        return observation, info


def test_disturbed_fraction_runs_each_seed_in_its_drawn_env_and_says_so(tmp_path):
    envs = {}

    def make_env(
        task, image_size, point_cloud, privileged, condition="nominal", position_steps="target"
    ):
        envs[condition] = DisturbableEnv(image_size, point_cloud, condition)
        return envs[condition]

    sim = SimpleNamespace(**{**vars(FAKE_SIM), "make_env": make_env})
    collect(_config(tmp_path / "ds", 12, disturb_fraction=0.5), sim)
    dataset = LeRobotV3Dataset(tmp_path / "ds")
    marked = {ep[SEED_COLUMN]: ep[DISTURBED_COLUMN] for ep in dataset.episodes}
    assert 0 < sum(marked.values()) < len(marked)  # both kinds, drawn per seed
    for ep in dataset.episodes:  # each episode ran in the env of its kind: 2 steps longer
        assert ep["length"] == 3 + ep[SEED_COLUMN] % 3 + 2 * ep[DISTURBED_COLUMN]
    # the draw is the seed's: a resumed run records the same episodes
    collect(_config(tmp_path / "resumed", 5, disturb_fraction=0.5), sim)
    collect(_config(tmp_path / "resumed", 12, disturb_fraction=0.5), sim)
    resumed = LeRobotV3Dataset(tmp_path / "resumed").episodes
    assert {ep[SEED_COLUMN]: ep[DISTURBED_COLUMN] for ep in resumed} == marked
    info = json.loads((tmp_path / "ds" / INFO_PATH).read_text())["tacvla"]
    assert info["disturbed_fraction"] == 0.5
    with pytest.raises(ValueError, match=r"recorded with --disturb-fraction 0\.5, not 0\.0"):
        collect(_config(tmp_path / "ds", 13), sim)
    with pytest.raises(ValueError, match=r"disturb_fraction: expected in \[0, 1\]"):
        collect(_config(tmp_path / "bad", 1, disturb_fraction=1.5), sim)
    plain = tmp_path / "plain"  # without the flag: no disturbed env, no column
    envs.clear()
    collect(_config(plain, 2), sim)
    assert set(envs) == {"nominal"}
    assert DISTURBED_COLUMN not in LeRobotV3Dataset(plain).episodes[0]


@pytest.mark.slow
def test_collects_one_real_episode(tmp_path):
    report = collect(CollectConfig(task="tight_shaft", episodes=1, out=tmp_path / "ds"))
    assert report.total_episodes == 1
    assert LeRobotV3Dataset(tmp_path / "ds").episode(0)[keys.FRONT_IMAGE].shape[1:] == (96, 96, 3)
    # The real env has what a perturbed run reads (the hand's state, the action bounds).
    collect(CollectConfig(task="tight_shaft", episodes=1, out=tmp_path / "dart", perturb_std=0.02))
    perturbed = LeRobotV3Dataset(tmp_path / "dart").episode(0)
    assert not np.array_equal(
        perturbed[keys.STATE], LeRobotV3Dataset(tmp_path / "ds").episode(0)[keys.STATE]
    )
    # ... and the real expert says when it closes in on the object
    out = tmp_path / "grasp"
    collect(CollectConfig(task="tight_shaft", episodes=1, out=out, grasp_perturb_std=0.005))
    assert not np.array_equal(
        LeRobotV3Dataset(out).episode(0)[keys.STATE],
        LeRobotV3Dataset(tmp_path / "ds").episode(0)[keys.STATE],
    )
    # ... and the real in-box expert grasps again after the disturbance
    out = tmp_path / "recovery"
    collect(CollectConfig(task="in_box", episodes=1, out=out, disturb_fraction=1.0))
    assert LeRobotV3Dataset(out).episodes[0][DISTURBED_COLUMN]
    with pytest.raises(ValueError, match="defined for the in-box task"):
        collect(
            CollectConfig(task="tight_shaft", episodes=1, out=tmp_path / "no", disturb_fraction=1.0)
        )


def test_steps_from_the_hand_are_recorded_and_not_mixed(tmp_path):
    steps = {}
    for origin in ("target", "hand"):
        out = tmp_path / origin
        collect(CollectConfig(task="tight_shaft", episodes=1, out=out, position_steps=origin))
        info = json.loads((out / "meta" / "info.json").read_text())["tacvla"]
        assert info.get("position_steps", "target") == origin
        steps[origin] = LeRobotV3Dataset(out).episode(0)[keys.ACTION]
    # the same seed, another origin: the expert's actions differ (goal minus hand, not target)
    assert not np.array_equal(steps["target"][:5], steps["hand"][:5])
    with pytest.raises(ValueError, match=r"recorded with --position-steps hand, not target"):
        collect(CollectConfig(task="tight_shaft", episodes=2, out=tmp_path / "hand"))


# --- a full disk (issue 11): one line, nothing half-written, a rerun with space finishes ----


@pytest.fixture
def small_disk(tmp_path):
    """A 192 KiB tmpfs (a few fake episodes fit), grown by calling it with a size in KiB."""
    mount = tmp_path / "disk"
    mount.mkdir()
    tried = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=192k", "tmpfs", str(mount)], capture_output=True
    )
    if tried.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {tried.stderr.decode().strip()}")

    def grow(kib: int) -> None:
        subprocess.run(["mount", "-o", f"remount,size={kib}k", str(mount)], check=True)

    yield mount, grow
    subprocess.run(["umount", "--lazy", str(mount)], check=True)  # a reader may hold a file


def _assert_full_disk_handled(out, error, episodes_wanted):
    assert error.errno == errno.ENOSPC and error.filename
    message = disk_full_message(out, error)
    saved = LeRobotV3Dataset(out).num_episodes  # readable after the failure
    assert 0 < saved < episodes_wanted
    assert f"while writing {error.filename}; {saved} episodes are saved" in message
    assert "\n" not in message
    assert not list(out.rglob("*.partial"))  # the failed write gave its space back
    assert not (out / DECODE_CACHE_DIR).exists()  # statistics write no decode cache


def test_full_disk_on_a_real_small_filesystem(small_disk):
    mount, grow = small_disk
    out = mount / "ds"
    with pytest.raises(OSError) as caught:
        collect(_config(out, 40), sim=FAKE_SIM)
    _assert_full_disk_handled(out, caught.value, 40)
    grow(16 * 1024)
    assert collect(_config(out, 40), sim=FAKE_SIM).total_episodes == 40
    assert LeRobotV3Dataset(out).stats is not None


def test_full_disk_simulated_mid_episode(tmp_path, monkeypatch):
    # Where no tmpfs can be mounted: the fourth video write fails as a full disk would.
    from tacvla.data import lerobot_v3

    calls = {"n": 0}
    real_encode = lerobot_v3.encode_video

    def encode_until_full(frames, path, *args):
        calls["n"] += 1
        if calls["n"] == 4:
            path.write_bytes(b"half a video")  # what a write leaves before ENOSPC
            raise OSError(errno.ENOSPC, "No space left on device")
        real_encode(frames, path, *args)

    monkeypatch.setattr(lerobot_v3, "encode_video", encode_until_full)
    out = tmp_path / "ds"
    with pytest.raises(OSError) as caught:
        collect(_config(out, 5), sim=FAKE_SIM)
    _assert_full_disk_handled(out, caught.value, 5)
    assert caught.value.filename.endswith(".mp4")
    monkeypatch.setattr(lerobot_v3, "encode_video", real_encode)
    assert collect(_config(out, 5), sim=FAKE_SIM).total_episodes == 5


def test_stale_partial_files_are_removed_on_resume(tmp_path):
    out = tmp_path / "ds"
    collect(_config(out, 2), sim=FAKE_SIM)
    for stale in (out / "meta/info.json.partial", out / "data/chunk-000/file-009.parquet.partial"):
        stale.write_bytes(b"left by a kill")
    collect(_config(out, 3), sim=FAKE_SIM)
    assert not list(out.rglob("*.partial"))

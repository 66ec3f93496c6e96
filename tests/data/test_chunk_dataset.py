import numpy as np
import pytest
import torch
from conftest import ACTION_DIM, IMAGE_SIZE, STATE_DIM, write_synthetic

from tacvla import keys
from tacvla.data.dataset import ChunkDataset, collate

LENGTHS = [5, 8, 3]  # the synthetic_dataset fixture


def _find(dataset, episode, frame):
    for i in range(len(dataset)):
        item = dataset[i]
        if (item["episode_index"], item["frame_index"]) == (episode, frame):
            return item
    raise AssertionError(f"no sample for episode {episode} frame {frame}")


def test_one_sample_per_frame_with_documented_shapes(synthetic_dataset):
    dataset = ChunkDataset(synthetic_dataset, action_horizon=4, include_point_cloud=True)
    assert len(dataset) == sum(LENGTHS)
    item = dataset[0]
    for key in keys.IMAGE_KEYS:
        assert item[key].shape == (IMAGE_SIZE, IMAGE_SIZE, 3) and item[key].dtype == torch.uint8
    assert item[keys.STATE].shape == (STATE_DIM,) and item[keys.STATE].dtype == torch.float32
    assert item[keys.TACTILE].shape == keys.TACTILE_SHAPE
    assert item[keys.POINT_CLOUD].shape == (16, 3)
    assert item[keys.ACTION].shape == (4, ACTION_DIM)
    assert item[keys.ACTION_IS_PAD].shape == (4,) and item[keys.ACTION_IS_PAD].dtype == torch.bool
    assert item[keys.PROMPT] == "task zero"


def test_action_chunk_starts_at_the_frame_and_pads_past_the_end(synthetic_dataset):
    dataset = ChunkDataset(synthetic_dataset, action_horizon=4)
    middle = _find(dataset, 1, 2)
    # synthetic action = (episode, frame, -frame)
    np.testing.assert_array_equal(middle[keys.ACTION][:, 1], [2, 3, 4, 5])
    assert not middle[keys.ACTION_IS_PAD].any()
    assert middle[keys.STATE][1] == 2 and middle[keys.PROMPT] == "task one"
    near_end = _find(dataset, 1, 6)  # episode 1 has frames 0..7
    np.testing.assert_array_equal(near_end[keys.ACTION][:, 1], [6, 7, 7, 7])
    assert near_end[keys.ACTION_IS_PAD].tolist() == [False, False, True, True]
    assert set(near_end[keys.ACTION][:, 0].tolist()) == {1}  # never the next episode


def test_observation_history_repeats_the_first_frame(synthetic_dataset):
    dataset = ChunkDataset(synthetic_dataset, action_horizon=2, n_obs_steps=3)
    first = _find(dataset, 2, 0)
    assert first[keys.STATE].shape == (3, STATE_DIM)
    assert first[keys.FRONT_IMAGE].shape == (3, IMAGE_SIZE, IMAGE_SIZE, 3)
    assert first[keys.STATE][:, 1].tolist() == [0, 0, 0]
    assert set(first[keys.STATE][:, 0].tolist()) == {2}
    later = _find(dataset, 2, 1)
    assert later[keys.STATE][:, 1].tolist() == [0, 0, 1]
    np.testing.assert_array_equal(later[keys.TACTILE][0], first[keys.TACTILE][0])


def test_episode_selection_and_several_datasets(tmp_path, synthetic_dataset):
    other = tmp_path / "other"
    write_synthetic(other, [6, 2], tasks=["another task"], first_episode=10)
    dataset = ChunkDataset([synthetic_dataset, other], action_horizon=3, episodes=[1])
    assert len(dataset) == LENGTHS[1] + 2
    assert {dataset[i][keys.PROMPT] for i in range(len(dataset))} == {"task one", "another task"}
    assert {dataset[i]["dataset_index"] for i in range(len(dataset))} == {0, 1}
    assert dataset.tasks == ["task zero", "task one", "another task"]
    assert dataset.stats[keys.ACTION]["count"].tolist() == [sum(LENGTHS) + 8]
    with pytest.raises(IndexError, match="episodes"):
        ChunkDataset(other, action_horizon=3, episodes=[5])


def test_collate_stacks_tensors_and_keeps_prompts(synthetic_dataset):
    dataset = ChunkDataset(synthetic_dataset, action_horizon=4)
    loader = torch.utils.data.DataLoader(dataset, batch_size=5, collate_fn=collate, shuffle=True)
    batch = next(iter(loader))
    assert batch[keys.ACTION].shape == (5, 4, ACTION_DIM)
    assert batch[keys.FRONT_IMAGE].shape == (5, IMAGE_SIZE, IMAGE_SIZE, 3)
    assert isinstance(batch[keys.PROMPT], list) and len(batch[keys.PROMPT]) == 5
    assert batch["episode_index"].dtype == torch.int64


def test_missing_feature_is_named(synthetic_dataset):
    with pytest.raises(KeyError, match=r"observation\.images\.side"):
        ChunkDataset(synthetic_dataset, action_horizon=2, cameras=["side"])


def test_frame_encoder_features_replace_images_and_are_cached_once(synthetic_dataset):
    from tacvla.data.features import FrameEncoder

    calls = []

    def encode(frames):  # (n, 32, 32, 3) -> (n, 2, 2, 3): block means, a stand-in tower
        calls.append(len(frames))
        return frames.reshape(len(frames), 2, 16, 2, 16, 3).mean(axis=(2, 4))

    encoder = FrameEncoder("block-means", encode)
    data = ChunkDataset(synthetic_dataset, action_horizon=2, frame_encoder=encoder)
    item = data[4]
    assert keys.FRONT_IMAGE not in item and keys.image_feature_key("front") in item
    cells = item[keys.image_feature_key("front")]
    assert cells.shape == (2, 2, 3) and cells.dtype == torch.float16
    grey = 40 + 5 * 4  # synthetic_frame's front grey level for episode 0, frame 4
    assert abs(float(cells.float().mean()) - grey) < 3  # lossy video keeps flat grey
    first = sum(calls)
    assert first == 2 * 16  # both cameras, every frame, once
    ChunkDataset(synthetic_dataset, action_horizon=2, frame_encoder=encoder)
    assert sum(calls) == first  # the second dataset reads the cache

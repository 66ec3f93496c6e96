import json

import pytest
import torch

from tacvla.checkpoint import (
    load_checkpoint,
    load_extra_json,
    load_extra_tensors,
    save_checkpoint,
)


def test_round_trip_with_extras(tmp_path):
    weights = {"a": torch.randn(3, 4), "b": torch.arange(5)}
    shared = torch.randn(4)
    weights["tied_1"], weights["tied_2"] = shared, shared  # tied storage must still save
    target = save_checkpoint(
        tmp_path / "ckpt",
        weights,
        {"name": "tiny", "width": 64},
        extra_tensors={"optimizer": {"m": torch.ones(2)}},
        extra_json={"trainer": {"step": 7}},
    )
    tensors, config = load_checkpoint(target)
    assert config == {"name": "tiny", "width": 64}
    for key, value in weights.items():
        assert torch.equal(tensors[key], value), key
    assert torch.equal(load_extra_tensors(target, "optimizer")["m"], torch.ones(2))
    assert load_extra_json(target, "trainer") == {"step": 7}


def test_overwrite_replaces_whole_folder(tmp_path):
    save_checkpoint(tmp_path / "c", {"x": torch.zeros(1)}, {"v": 1}, extra_json={"old": 1})
    save_checkpoint(tmp_path / "c", {"x": torch.ones(1)}, {"v": 2})
    tensors, config = load_checkpoint(tmp_path / "c")
    assert config == {"v": 2} and tensors["x"].item() == 1.0
    assert not (tmp_path / "c" / "old.json").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c"]  # no staging left behind


def test_failed_write_keeps_previous_checkpoint(tmp_path):
    save_checkpoint(tmp_path / "c", {"x": torch.zeros(1)}, {"v": 1})
    with pytest.raises(TypeError):
        save_checkpoint(tmp_path / "c", {"x": torch.ones(1)}, {"v": object()})
    tensors, config = load_checkpoint(tmp_path / "c")
    assert config == {"v": 1} and tensors["x"].item() == 0.0


def test_pickle_is_refused(tmp_path):
    folder = tmp_path / "pickled"
    folder.mkdir()
    torch.save({"x": torch.zeros(1)}, folder / "pytorch_model.bin")
    (folder / "config.json").write_text(json.dumps({}))
    with pytest.raises(FileNotFoundError, match="pickled"):
        load_checkpoint(folder)

"""Files written whole or not at all, whoever writes them (`tacvla.atomic_files`)."""

import errno
import json

import pytest

from tacvla import atomic_files, checkpoint
from tacvla.atomic_files import TEMPORARY_SUFFIX, write_atomic, write_text_atomic
from tacvla.benchmark.cache import write_json


def test_two_writers_of_one_file_at_once_each_rename_a_whole_file(tmp_path):
    # Two trainings decoding one dataset's videos into its cache at the same moment: the
    # inner writer finishes while the outer is still writing. With one shared temporary name
    # the outer's rename found its temporary gone (FileNotFoundError) and the run died.
    target = tmp_path / "cache" / "frames.npy"

    def outer(tmp):
        tmp.write_text("outer")
        write_atomic(target, lambda inner_tmp: inner_tmp.write_text("inner"))
        assert target.read_text() == "inner" and tmp.read_text() == "outer"

    write_atomic(target, outer)
    assert target.read_text() == "outer"  # the last rename wins, whole
    assert [p.name for p in target.parent.iterdir()] == ["frames.npy"]  # no temporary left


@pytest.mark.parametrize(
    "write_whole",
    [
        lambda path, text: write_text_atomic(path, text),
        lambda path, text: write_json(path, {"text": text}),
        lambda path, text: checkpoint.add_file(path.parent, path.name, text),
    ],
    ids=["write_text_atomic", "benchmark_ledger", "checkpoint_file"],
)
def test_every_writer_leaves_the_old_file_whole_when_a_write_dies(
    tmp_path, monkeypatch, write_whole
):
    # The benchmark's ledgers and a checkpoint's files each had their own temporary scheme
    # (one fixed name each); they now share this one. A write that dies midway (here its
    # rename) leaves the previous file and no temporary.
    target = tmp_path / "run" / "costs.json"
    write_whole(target, "old")
    before = target.read_text()

    def die(*_):
        raise OSError(errno.EIO, "input/output error")

    monkeypatch.setattr("os.replace", die)
    with pytest.raises(OSError):
        write_whole(target, "new")
    assert target.read_text() == before
    assert [p.name for p in target.parent.iterdir()] == ["costs.json"]  # no temporary left


def test_a_failed_write_removes_its_temporary_and_names_the_file(tmp_path):
    target = tmp_path / "data" / "file-000.parquet"

    def full_disk(tmp):
        tmp.write_bytes(b"half a table")
        raise OSError(errno.ENOSPC, "No space left on device")  # no file name, as a codec says

    with pytest.raises(OSError) as caught:
        write_atomic(target, full_disk)
    assert caught.value.errno == errno.ENOSPC and caught.value.filename == str(target)
    assert not target.exists() and list(target.parent.iterdir()) == []


def test_a_durable_write_reaches_the_disk_before_the_rename(tmp_path, monkeypatch):
    target = tmp_path / "manifest.json"
    target.write_text("old")
    flushed = []

    def record(path):
        flushed.append((path.name, path.read_text(), target.read_text()))

    monkeypatch.setattr(atomic_files, "fsync", record)
    write_text_atomic(target, json.dumps({"new": 1}), durable=True)
    [(name, content, target_then)] = flushed
    assert name.startswith(".manifest.json.") and name.endswith(TEMPORARY_SUFFIX)  # hidden
    assert content == '{"new": 1}' and target_then == "old"
    write_text_atomic(target, "plain")
    assert len(flushed) == 1  # not durable: no fsync

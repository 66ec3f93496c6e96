import json
import subprocess
import sys

from tacvla.provenance import git_commit, provenance, write_result_json


def test_commit_is_the_checkouts_head():
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode != 0:  # not a git checkout (e.g. an installed wheel)
        assert git_commit() == "unknown"
        return
    assert git_commit().removesuffix("-dirty") == head.stdout.strip()


def test_result_json_carries_command_and_commit(tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["/some/bin/tacvla", "bench", "latency", "--json", "x y"])
    path = write_result_json(tmp_path / "deep" / "r.json", {"ratio": 1.5})
    written = json.loads(path.read_text())
    assert written["ratio"] == 1.5
    assert written["provenance"]["command"] == "tacvla bench latency --json 'x y'"
    assert written["provenance"]["commit"] == git_commit()
    assert provenance("cmd")["command"] == "cmd"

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


def test_changed_results_do_not_make_the_code_dirty(tmp_path):
    def git(*args):
        subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args],
                       cwd=tmp_path, check=True, capture_output=True)  # fmt: skip

    (tmp_path / "src").mkdir()
    (tmp_path / "results").mkdir()
    (tmp_path / "src" / "code.py").write_text("x = 1\n")
    (tmp_path / "results" / "r.json").write_text("{}\n")
    git("init", "-q")
    git("add", ".")
    git("commit", "-qm", "one")
    head = git_commit(tmp_path / "src")
    assert len(head) == 40 and not head.endswith("-dirty")
    (tmp_path / "results" / "r.json").write_text('{"a": 1}\n')  # a report rewritten
    assert git_commit(tmp_path / "src") == head
    (tmp_path / "src" / "code.py").write_text("x = 2\n")  # the code changed
    assert git_commit(tmp_path / "src") == head + "-dirty"

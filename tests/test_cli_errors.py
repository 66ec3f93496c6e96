"""Expected failures end as one line on stderr and exit status 1, never a traceback (issue
11, section 4). Each case below ended in a traceback, or in a line that did not name the
file, before it was fixed."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import pytest

from tacvla import cli

pytestmark = pytest.mark.timeout(120)


def _dataset(root: Path, info: object) -> str:
    (root / "meta").mkdir(parents=True)
    text = info if isinstance(info, str) else json.dumps(info)
    (root / "meta" / "info.json").write_text(text)
    return str(root)


def _closed_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


# case -> (argv from the test's tmp folder, what the one line must say)
CASES = {
    "unknown method": (
        lambda tmp: ["train", "--method", "nosuch", "--datasets", str(tmp)],
        "unknown method 'nosuch'; known methods: [",
    ),
    "override of the wrong type": (
        lambda tmp: [
            *("train", "--model-config", "tiny", "--model-override", "action_horizon=abc"),
            *("--datasets", str(tmp)),
        ],
        "override: field action_horizon: expected an int >= 1, got 'abc'",
    ),
    "baseline override out of range": (
        lambda tmp: [
            *("train", "--method", "diffusion_policy", "--model-override", "horizon=-2"),
            *("--datasets", str(tmp)),
        ],
        "override: field horizon: expected an int >= 1, got -2",
    ),
    "dataset info.json not JSON": (
        lambda tmp: ["train", "--datasets", _dataset(tmp / "ds", "{not json")],
        "ds/meta/info.json: not valid JSON",
    ),
    "dataset info.json a list": (
        lambda tmp: ["train", "--datasets", _dataset(tmp / "ds", [1, 2])],
        "ds/meta/info.json: expected a JSON object, got list",
    ),
    "dataset info.json without fps": (
        lambda tmp: ["train", "--datasets", _dataset(tmp / "ds", {"codebase_version": "v3.0"})],
        "ds/meta/info.json: expected fps, features (an object) and data_path",
    ),
    "serve port out of range": (
        lambda tmp: ["serve", "--config", "tiny", "--random-init", "--port", "99999"],
        "port must be in 0..65535",
    ),
    "eval against no server": (
        lambda tmp: [
            *("eval", "--remote", f"ws://127.0.0.1:{_closed_port()}", "--episodes", "1"),
            *("--output-dir", str(tmp / "eval")),
        ],
        "cannot reach policy server ws://127.0.0.1:",
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_expected_failure_is_one_line(case, tmp_path, capsys):
    make_argv, expected = CASES[case]
    argv = make_argv(tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        cli.main(argv)
    assert exit_info.value.code == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"tacvla {argv[0]}: "), err
    assert expected in lines[0]


def test_debug_shows_the_traceback(tmp_path):
    with pytest.raises(KeyError, match="unknown method"):
        cli.main(["train", "--debug", "--method", "nosuch", "--datasets", str(tmp_path)])

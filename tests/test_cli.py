import pytest

from tacvla import cli


def test_help_lists_every_command(capsys):
    cli.main([])
    out = capsys.readouterr().out
    for name in cli.COMMANDS:
        assert name in out


def test_unknown_command_exits_with_usage(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["no-such-command"])
    assert exc.value.code == 2
    assert "unknown command" in capsys.readouterr().err


def test_every_command_target_is_importable():
    import importlib

    missing = []
    for name, (target, _) in cli.COMMANDS.items():
        module_name, function_name = target.split(":")
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            missing.append(f"{name}: {exc}")
            continue
        assert callable(getattr(module, function_name)), name
    assert not missing, missing

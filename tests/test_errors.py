"""run_command: the one way an entry point turns a user error into its line and exit code."""

from __future__ import annotations

import pytest

from moomins.errors import ConfigError, run_command


def test_a_user_error_is_one_error_line_and_its_exit_code(capsys: pytest.CaptureFixture[str]) -> None:
    def body() -> int:
        raise ConfigError("data.scene_dir=/nope: no such folder; point it at a BOP scene")

    assert run_command(body) == 2
    err = capsys.readouterr().err
    assert err == "error: data.scene_dir=/nope: no such folder; point it at a BOP scene\n"


def test_ctrl_c_is_130_and_a_normal_body_returns_its_code(capsys: pytest.CaptureFixture[str]) -> None:
    def interrupted() -> int:
        raise KeyboardInterrupt

    assert run_command(interrupted) == 130 and capsys.readouterr().err == "interrupted\n"
    assert run_command(lambda: 0) == 0


def test_other_exceptions_are_not_swallowed() -> None:
    def broken() -> int:
        raise RuntimeError("a bug, not a user error")

    with pytest.raises(RuntimeError):
        run_command(broken)

"""Invalid config files and command lines: exit code 2 and a message naming the field and fix."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

SONQLD = [sys.executable, "-m", "sonqld.cli"]


def _run(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*SONQLD, *argv], capture_output=True, text=True, timeout=60, check=False)


@pytest.mark.parametrize(
    ("toml", "field", "fix"),
    [
        (
            "[dofs.yaw.learning]\nepsilon = 2.0\n",
            "dofs.yaw.learning.epsilon",
            "less than or equal to 1",
        ),
        (
            "[learner]\ncheckpoint_keep = 0\n",
            "learner.checkpoint_keep",
            "greater than or equal to 1",
        ),
        ("[daemon]\nstale_aftr = 3\n", "daemon.stale_aftr", "unknown field: remove it"),
        ('robot = "URIS 1"\n', "robot", "[a-z0-9_-]"),
        ("[learner\n", "", "Expected ']'"),
    ],
)
@pytest.mark.parametrize("command", ["run", "learn"])
def test_invalid_config_exits_2_naming_field_and_fix(
    tmp_path: Path, command: str, toml: str, field: str, fix: str
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(toml)
    done = _run(command, "--config", str(path))
    assert done.returncode == 2, done.stderr
    assert "invalid config" in done.stderr and field in done.stderr and fix in done.stderr


def test_missing_config_and_bad_arguments_exit_2(tmp_path: Path) -> None:
    done = _run("run", "--config", str(tmp_path / "nope.toml"))
    assert done.returncode == 2 and "No such file" in done.stderr
    for argv in (["run"], ["learn", "--bogus"], ["status", "--timeout", "x"], ["nothing"]):
        done = _run(*argv)
        assert done.returncode == 2 and "usage:" in done.stderr, argv

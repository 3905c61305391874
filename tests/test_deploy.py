"""The shipped systemd units: the settings operations.md promises, and commands that exist."""

from __future__ import annotations

import argparse
import configparser
import shlex
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import plant_sim.cli
from sonqld.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
UNITS = ROOT / "deploy" / "systemd"
VENV_BIN = "/opt/sonqld/venv/bin/"
NAMES = ["sonqld-daemon", "sonqld-learner", "sonqld-plant", "sonqld-dashboard", "sonqld-router"]
HARDENING = {
    "NoNewPrivileges": "yes",
    "ProtectSystem": "strict",
    "ProtectHome": "yes",
    "PrivateTmp": "yes",
    "User": "sonqld",
    "Group": "sonqld",
    "ConfigurationDirectory": "sonqld",
    "Type": "notify",
    "NotifyAccess": "main",
    "Restart": "on-failure",
}


def _unit(name: str) -> configparser.RawConfigParser:
    parser = configparser.RawConfigParser(strict=True, interpolation=None)
    parser.optionxform = str  # type: ignore[assignment,method-assign]  # keys are case-sensitive
    parser.read_string((UNITS / f"{name}.service").read_text())
    return parser


def _seconds(value: str) -> float:
    units = {"ms": 0.001, "s": 1.0, "min": 60.0}
    for suffix, factor in units.items():
        if value.endswith(suffix) and value[: -len(suffix)].replace(".", "").isdigit():
            return float(value[: -len(suffix)]) * factor
    return float(value)


@pytest.mark.parametrize("name", NAMES)
def test_common_settings(name: str) -> None:
    service = _unit(name)["Service"]
    for key, value in HARDENING.items():
        assert service.get(key) == value, f"{name}: {key}"
    assert _seconds(service["WatchdogSec"]) > 0
    assert "Description" in _unit(name)["Unit"]
    assert _unit(name)["Install"]["WantedBy"] == "multi-user.target"


def test_only_the_daemon_may_go_real_time() -> None:
    daemon = _unit("sonqld-daemon")["Service"]
    assert daemon["CapabilityBoundingSet"] == "CAP_SYS_NICE"
    assert daemon["AmbientCapabilities"] == "CAP_SYS_NICE"
    assert int(daemon["LimitRTPRIO"]) >= 20  # appconfig's default SCHED_FIFO priority
    assert "RestrictRealtime" not in daemon
    for name in NAMES[1:]:
        service = _unit(name)["Service"]
        assert service["CapabilityBoundingSet"] == "", name
        assert "AmbientCapabilities" not in service, name
        assert service["RestrictRealtime"] == "yes", name


def test_learner_is_low_priority_and_keeps_state() -> None:
    learner = _unit("sonqld-learner")["Service"]
    assert learner["StateDirectory"] == "sonqld"
    assert learner["CPUSchedulingPolicy"] in ("batch", "idle")
    assert int(learner["Nice"]) > int(_unit("sonqld-dashboard")["Service"].get("Nice", "0"))


def test_reload_is_sighup_exactly_where_it_is_handled() -> None:
    for name in ("sonqld-daemon", "sonqld-learner"):  # both reload live fields on SIGHUP
        assert _unit(name)["Service"]["ExecReload"] == "/bin/kill -HUP $MAINPID"
    for name in ("sonqld-plant", "sonqld-dashboard", "sonqld-router"):
        assert "ExecReload" not in _unit(name)["Service"]


def test_watchdog_leaves_the_daemon_several_ticks() -> None:
    sample_time = 0.3  # AppConfig.sample_time's default
    assert _seconds(_unit("sonqld-daemon")["Service"]["WatchdogSec"]) >= 5 * sample_time


def _console_scripts() -> set[str]:
    return set(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"])


@pytest.mark.parametrize(
    ("name", "command"),
    [
        ("sonqld-daemon", "run"),
        ("sonqld-learner", "learn"),
        ("sonqld-dashboard", "dashboard"),
        ("sonqld-router", "router"),
    ],
)
def test_sonqld_exec_start_parses(name: str, command: str) -> None:
    argv = shlex.split(_unit(name)["Service"]["ExecStart"])
    assert argv[0] == VENV_BIN + "sonqld" and "sonqld" in _console_scripts()
    args = build_parser().parse_args(argv[1:])
    assert args.command == command
    config = getattr(args, "config", None)
    if config is not None:  # what ConfigurationDirectory=sonqld makes /etc/sonqld
        assert str(config).startswith("/etc/sonqld/")


def test_plant_exec_start_parses(monkeypatch: pytest.MonkeyPatch) -> None:
    argv = shlex.split(_unit("sonqld-plant")["Service"]["ExecStart"])
    assert argv[0] == VENV_BIN + "plant-sim" and "plant-sim" in _console_scripts()
    seen: list[argparse.Namespace] = []

    def fake_run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
        seen.append(args)
        return 0

    monkeypatch.setattr(plant_sim.cli, "_run_uris", fake_run)
    assert plant_sim.cli.main(argv[1:]) == 0
    assert seen[0].plant == "uris" and seen[0].robot == ["uris1"]


def test_sysusers_declares_the_units_user(tmp_path: Path) -> None:
    lines = [
        line.split()
        for line in (UNITS / "sonqld.sysusers").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    assert [fields[:2] for fields in lines] == [["u", "sonqld"]]
    tool = shutil.which("systemd-sysusers")
    if tool is None:
        return
    (tmp_path / "etc").mkdir()
    subprocess.run(
        [tool, f"--root={tmp_path}", str(UNITS / "sonqld.sysusers")],
        check=True,
        capture_output=True,
        timeout=30,
    )
    assert (tmp_path / "etc" / "passwd").read_text().startswith("sonqld:")


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="needs systemd-analyze")
def test_systemd_analyze_verify(tmp_path: Path) -> None:
    """systemd's own parser: unknown keys and bad values are only warnings, so any output fails."""
    bin_dir = Path(sys.executable).parent
    if not (bin_dir / "sonqld").exists() or not (bin_dir / "plant-sim").exists():
        pytest.skip("the console scripts are not installed next to this python")
    for name in NAMES:
        text = (UNITS / f"{name}.service").read_text().replace(VENV_BIN, f"{bin_dir}/")
        (tmp_path / f"{name}.service").write_text(text)
    result = subprocess.run(
        ["systemd-analyze", "verify", "--man=no", *(str(tmp_path / f"{n}.service") for n in NAMES)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    ours = [line for line in result.stderr.splitlines() if "sonqld-" in line]
    assert result.returncode == 0 and ours == [], result.stderr

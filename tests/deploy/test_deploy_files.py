"""The systemd unit and the install script: hardening, credentials wired, staging install."""

from __future__ import annotations

import configparser
import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "systemd" / "towerwatch.service"
INSTALL = ROOT / "deploy" / "install.sh"
EXAMPLE = ROOT / "configs" / "tower.example.toml"


def _unit() -> dict[str, list[str]]:
    """Key -> values of the unit's [Service] section (systemd keys may repeat)."""
    values: dict[str, list[str]] = {}
    section = ""
    for raw in UNIT.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        values.setdefault(f"{section}.{key}", []).append(value)
    return values


def test_unit_caps_the_malloc_arenas() -> None:
    # Without the cap, glibc keeps one arena per worker thread and resident memory steps up.
    env = dict(v.partition("=")[::2] for v in _unit()["Service.Environment"])
    assert env.get("MALLOC_ARENA_MAX") == "2"


def test_unit_is_a_hardened_notify_service() -> None:
    unit = _unit()
    expected = {
        "Service.Type": "notify",
        "Service.Restart": "on-failure",
        "Service.NoNewPrivileges": "yes",
        "Service.ProtectSystem": "strict",
        "Service.StateDirectory": "towerwatch",
        "Service.User": "towerwatch",
        "Service.PrivateTmp": "yes",
        "Service.ProtectHome": "yes",
    }
    for key, value in expected.items():
        assert unit.get(key) == [value], key
    assert int(unit["Service.WatchdogSec"][0]) > 0
    assert "run --config /etc/towerwatch/tower.toml" in unit["Service.ExecStart"][0]


def test_every_credential_the_example_config_names_is_loaded_by_the_unit() -> None:
    named = set(re.findall(r'credential\s*=\s*"([^"]+)"', EXAMPLE.read_text()))
    # Commented-out examples (e.g. the PostgreSQL password) are optional.
    active = {
        name
        for line in EXAMPLE.read_text().splitlines()
        if not line.lstrip().startswith("#")
        for name in re.findall(r'credential\s*=\s*"([^"]+)"', line)
    }
    loaded = {v.split(":", 1)[0] for v in _unit()["Service.LoadCredential"]}
    assert active and active <= loaded, active - loaded
    assert loaded <= named


def test_install_script_stages_files_with_safe_modes_and_keeps_existing_config(
    tmp_path: Path,
) -> None:
    def install() -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            ["bash", str(INSTALL), "--root", str(tmp_path), "--skip-venv"],
            capture_output=True,
            text=True,
            check=False,
        )

    first = install()
    assert first.returncode == 0, first.stderr
    etc = tmp_path / "etc" / "towerwatch"
    assert (tmp_path / "etc/systemd/system/towerwatch.service").read_text() == UNIT.read_text()
    assert etc.joinpath("tower.toml").read_text() == EXAMPLE.read_text()
    assert oct(etc.stat().st_mode & 0o777) == "0o750"
    assert oct((etc / "credentials").stat().st_mode & 0o777) == "0o700"
    assert oct((etc / "tower.toml").stat().st_mode & 0o777) == "0o640"
    assert "missing credentials" in first.stdout
    (etc / "tower.toml").write_text("# edited on site\n")
    for name in ("camera-left-password", "camera-right-password", "api-admin-key"):
        (etc / "credentials" / name).write_text("secret\n")
    second = install()
    assert second.returncode == 0, second.stderr
    assert (etc / "tower.toml").read_text() == "# edited on site\n"  # never overwritten
    assert "missing credentials" not in second.stdout


def test_install_script_refuses_unknown_options() -> None:
    result = subprocess.run(
        ["bash", str(INSTALL), "--bogus"], capture_output=True, text=True, check=False
    )
    assert result.returncode == 2
    assert "unknown option --bogus" in result.stderr


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_rates_the_unit_exposure_low() -> None:
    result = subprocess.run(
        ["systemd-analyze", "security", "--offline=yes", str(UNIT)],
        capture_output=True,
        text=True,
        check=False,
    )
    match = re.search(r"Overall exposure level for \S+: ([0-9.]+)", result.stdout)
    if match is None:
        pytest.skip(f"systemd-analyze security --offline unsupported here: {result.stderr[:200]}")
    assert float(match.group(1)) <= 2.0, result.stdout[-2000:]


def test_unit_parses_as_ini() -> None:
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.read_string(UNIT.read_text())
    assert {"Unit", "Service", "Install"} <= set(parser.sections())

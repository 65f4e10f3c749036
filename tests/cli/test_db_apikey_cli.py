"""`towerwatch db` and `towerwatch apikey` against a SQLite file and a config file."""

from __future__ import annotations

import hashlib
import json
import sqlite3
from pathlib import Path

import pytest
from cli_helpers import run

from towerwatch.storage.migrate import head_revision

REPO = Path(__file__).resolve().parents[2]


def test_upgrade_create_and_revoke_a_key(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'tw.sqlite3'}"
    code, out, err = run(["db", "upgrade", "--database-url", url])
    assert code == 0, err
    assert json.loads(out)["revision"] == head_revision()
    code, out, err = run(
        ["apikey", "create", "--role", "operator", "--name", "ops-desk", "--database-url", url]
    )
    assert code == 0, err
    made = json.loads(out)
    assert made["role"] == "operator" and made["token"].startswith("tw_")
    rows = sqlite3.connect(tmp_path / "tw.sqlite3").execute("SELECT * FROM api_keys").fetchall()
    flat = json.dumps([list(map(str, r)) for r in rows])
    assert made["token"] not in flat  # only the digest is stored
    assert hashlib.sha256(made["token"].encode()).hexdigest() in flat
    code, out, _ = run(["apikey", "revoke", "--id", str(made["id"]), "--database-url", url])
    assert code == 0 and json.loads(out)["revoked"] is True
    code, _, err = run(["apikey", "revoke", "--id", "999", "--database-url", url])
    assert code == 2 and "no API key with id 999" in err
    code, out, _ = run(["db", "downgrade", "--database-url", url])
    assert code == 0 and json.loads(out)["revision"] is None


def test_db_takes_the_database_from_the_tower_config(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    env_dir = tmp_path / "data"
    env_dir.mkdir()
    path = tmp_path / "tower.toml"
    path.write_text((REPO / "configs" / "demo.toml").read_text())
    monkeypatch.setenv("TOWERWATCH_DATA_DIR", str(env_dir))
    code, out, err = run(["db", "upgrade", "--config", str(path)])
    assert code == 0, err
    assert json.loads(out)["revision"] == head_revision()
    assert list(env_dir.glob("*.sqlite3"))


def test_bad_options_exit_2_with_one_line(tmp_path: Path) -> None:
    code, _, err = run(["apikey", "create", "--role", "admin", "--database-url", "sqlite://"])
    assert code == 2 and "--name" in err and len(err.strip().splitlines()) == 1
    code, _, err = run(["db", "upgrade", "--database-url", "not a url"])
    assert code == 2 and "--database-url" in err
    bad = tmp_path / "bad.toml"
    bad.write_text("tower_id = 1\nno_such_key = 2\n")
    code, _, err = run(["db", "upgrade", "--config", str(bad)])
    assert code == 2 and "no_such_key" in err and len(err.strip().splitlines()) == 1

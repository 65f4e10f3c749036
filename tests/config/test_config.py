"""Config tree and loader: files, unknown keys, bounds, env overrides, secrets, thresholds."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from towerwatch.config import (
    DEFAULT_CLEARANCES_BY_KV,
    ConfigError,
    TowerConfig,
    config_from_dict,
    load_config,
    voltage_class_for,
)

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
DEMO = CONFIGS / "demo.toml"
EXAMPLE = CONFIGS / "tower.example.toml"
SECRET = "Zq7-very-secret-Xk2"


def demo_dict() -> dict[str, Any]:
    with DEMO.open("rb") as fh:
        return tomllib.load(fh)


def creds_dir(tmp_path: Path) -> Path:
    d = tmp_path / "creds"
    d.mkdir()
    for name in ("camera-left-password", "camera-right-password", "api-admin-key"):
        (d / name).write_text(f"{SECRET}-{name}\n")
    return d


def errors_of(data: dict[str, Any], env: dict[str, str] | None = None) -> str:
    with pytest.raises(ConfigError) as info:
        config_from_dict(data, env=env or {})
    return str(info.value)


# ---------------------------------------------------------------- the shipped files


def test_demo_config_loads_with_the_simulator_ports_and_scene_conductors() -> None:
    cfg = load_config(DEMO, env={})
    assert (cfg.cameras.left.onvif_port, cfg.cameras.left.isapi_port) == (18000, 18001)
    assert (cfg.cameras.right.onvif_port, cfg.cameras.right.isapi_port) == (18010, 18011)
    assert cfg.cameras.right.rtsp_url == "rtsp://127.0.0.1:18012/Streaming/Channels/101"
    assert cfg.cameras.left.password.get_secret_value() == "sim-Passw0rd"
    assert [c.name for c in cfg.conductors] == ["A", "B", "C"]
    assert cfg.conductors[1].A_gcs == (0.0, 0.0, 29.0)
    assert cfg.storage.database_url == "sqlite:////tmp/towerwatch-demo/towerwatch.sqlite3"
    assert cfg.thresholds.voltage_class_kv == 220
    assert cfg.api.host == "127.0.0.1" and cfg.api.cors_origins == []


def test_demo_conductors_match_the_demo_scene() -> None:
    import json

    scene_file = Path(__file__).resolve().parents[2] / "src/towerwatch/sim/scenes/demo.json"
    scene = json.loads(scene_file.read_text())
    cfg = load_config(DEMO, env={})
    got = [(c.name, list(c.A_gcs), list(c.B_gcs), c.sag_m) for c in cfg.conductors]
    want = [(c["name"], c["A_gcs"], c["B_gcs"], c["sag_m"]) for c in scene["conductors"]]
    assert got == want


def test_example_config_loads_with_systemd_credentials(tmp_path: Path) -> None:
    d = creds_dir(tmp_path)
    cfg = load_config(EXAMPLE, env={"CREDENTIALS_DIRECTORY": str(d), "STATE_DIRECTORY": "/s"})
    assert cfg.cameras.left.password.get_secret_value() == f"{SECRET}-camera-left-password"
    assert cfg.api.bootstrap_admin_key is not None
    assert cfg.data_dir == Path("/s")
    assert cfg.storage.database_url == "sqlite:////s/towerwatch.sqlite3"
    assert cfg.thresholds.crane.warning.vertical_m == 10.0  # the site's override
    assert cfg.thresholds.crane.critical.vertical_m == 6.0  # the 220 kV default


def test_example_config_without_credentials_names_each_secret_key() -> None:
    with pytest.raises(ConfigError) as info:
        load_config(EXAMPLE, env={})
    msg = str(info.value)
    assert "cameras.left.password: credential 'camera-left-password'" in msg
    assert "api.bootstrap_admin_key:" in msg


def test_unreadable_and_malformed_files_are_config_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml", env={})
    bad = tmp_path / "bad.toml"
    bad.write_text("tower_id = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad, env={})


# ---------------------------------------------------------------- refusals name the key


def test_unknown_keys_are_refused_naming_the_key() -> None:
    data = demo_dict()
    data["cameras"]["left"]["hostname"] = "x"
    data["views"][0]["intervall_s"] = 5
    data["thresholds"]["tre"] = {}
    msg = errors_of(data)
    assert "cameras.left.hostname: Extra inputs are not permitted" in msg
    assert "views[0].intervall_s: Extra inputs are not permitted" in msg
    assert "thresholds.tre: Extra inputs are not permitted" in msg


@pytest.mark.parametrize(
    ("path", "value", "expected"),
    [
        (
            ("cameras", "left", "isapi_port"),
            70000,
            "cameras.left.isapi_port: Input should be less than or equal to 65535",
        ),
        (
            ("cameras", "right", "ptz_protocol"),
            "visca",
            "cameras.right.ptz_protocol: Input should be 'onvif' or 'isapi'",
        ),
        (
            ("views", 0, "interval_s"),
            1.0,
            "views[0].interval_s: Input should be greater than or equal to 10",
        ),
        (("views", 0, "corridor_far_m"), 50.0, "views[0]: corridor_far_m must be greater"),
        (("conductors", 0, "sag_m"), -1.0, "conductors[0].sag_m: Input should be greater"),
        (("conductors", 2, "A_gcs"), [7.0, 0.0], "conductors[2].A_gcs[2]: Field required"),
        (("line_voltage_kv",), 0, "line_voltage_kv: Input should be greater than 0"),
        (("storage", "retention_days"), 0, "storage.retention_days: Input should be greater"),
        (("api", "port"), 0, "api.port: Input should be greater than or equal to 1"),
        (("schedule", "jitter_s"), -1, "schedule.jitter_s: Input should be greater"),
    ],
)
def test_bounds_violations_name_the_key(path: tuple[Any, ...], value: Any, expected: str) -> None:
    data = demo_dict()
    node: Any = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    assert expected in errors_of(data)


def test_missing_required_fields_are_named() -> None:
    data = demo_dict()
    del data["tower_id"]
    del data["cameras"]["left"]["host"]
    del data["views"][0]["left_preset_id"]
    msg = errors_of(data)
    assert "tower_id: Field required" in msg
    assert "cameras.left.host: Field required" in msg
    assert "views[0].left_preset_id: Field required" in msg


def test_duplicate_names_and_threshold_order_are_refused() -> None:
    data = demo_dict()
    data["views"].append(dict(data["views"][0]))
    data["thresholds"]["tree"] = {"critical": {"vertical_m": 20.0}}
    msg = errors_of(data)
    assert "views: duplicate view name 'span-ahead'" in msg
    assert "thresholds.tree: vertical_m must satisfy notice >= warning >= critical" in msg


# ---------------------------------------------------------------- environment overrides


def test_env_overrides_top_level_nested_and_list_elements() -> None:
    env = {
        "TOWERWATCH_TOWER_ID": "T-from-env",
        "TOWERWATCH_API__PORT": "9001",
        "TOWERWATCH_CAMERAS__LEFT__ISAPI_PORT": "28001",
        "TOWERWATCH_CAMERAS__RIGHT__ISAPI_HTTPS": "true",
        "TOWERWATCH_VIEWS__0__INTERVAL_S": "60",
        "TOWERWATCH_THRESHOLDS__CRANE__WARNING__VERTICAL_M": "9.5",
        "TOWERWATCH_API__CORS_ORIGINS": '["https://ops.example"]',
        "TOWERWATCH_DEBUG": "1",  # not a config key
        "OTHER": "ignored",
    }
    cfg = load_config(DEMO, env=env)
    assert cfg.tower_id == "T-from-env"
    assert cfg.api.port == 9001
    assert cfg.cameras.left.isapi_port == 28001
    assert cfg.cameras.right.isapi_https is True
    assert cfg.views[0].interval_s == 60.0
    assert cfg.thresholds.crane.warning.vertical_m == 9.5
    assert cfg.thresholds.crane.critical.vertical_m == 6.0
    assert cfg.api.cors_origins == ["https://ops.example"]


def test_env_override_errors_name_the_key_and_the_variable() -> None:
    env = {"TOWERWATCH_CAMERAS__LEFT__ISAPI_PORT": "70000", "TOWERWATCH_API__PORTT": "1"}
    with pytest.raises(ConfigError) as info:
        load_config(DEMO, env=env)
    msg = str(info.value)
    assert (
        "cameras.left.isapi_port: Input should be less than or equal to 65535 "
        "(from TOWERWATCH_CAMERAS__LEFT__ISAPI_PORT)" in msg
    )
    assert "api.portt: Extra inputs are not permitted (from TOWERWATCH_API__PORTT)" in msg
    with pytest.raises(ConfigError, match="views has no element 5"):
        load_config(DEMO, env={"TOWERWATCH_VIEWS__5__INTERVAL_S": "60"})
    with pytest.raises(ConfigError, match="tower_id is not a table"):
        load_config(DEMO, env={"TOWERWATCH_TOWER_ID__X": "1"})


def test_env_override_does_not_touch_the_input_dict() -> None:
    data = demo_dict()
    before = copy.deepcopy(data)
    config_from_dict(data, env={"TOWERWATCH_CAMERAS__LEFT__HOST": "10.0.0.9"})
    assert data == before


# ---------------------------------------------------------------- secrets


def test_secret_from_env_and_from_files(tmp_path: Path) -> None:
    (tmp_path / "right.pw").write_text(SECRET + "-file\n")
    data = demo_dict()
    data["cameras"]["left"]["password"] = {"env": "LEFT_PW"}
    data["cameras"]["right"]["password"] = {"file": "right.pw"}
    data["storage"]["database_url"] = "postgresql+psycopg://tw@127.0.0.1:5432/tw"
    data["storage"]["database_password"] = {"credential": "db"}
    d = creds_dir(tmp_path)
    (d / "db").write_text(SECRET + "-db")
    env = {"LEFT_PW": SECRET + "-env", "CREDENTIALS_DIRECTORY": str(d)}
    cfg = config_from_dict(data, env=env, base_dir=tmp_path)
    assert cfg.cameras.left.password.get_secret_value() == SECRET + "-env"
    assert cfg.cameras.right.password.get_secret_value() == SECRET + "-file"
    assert cfg.storage.database_password is not None
    assert cfg.storage.database_password.get_secret_value() == SECRET + "-db"
    assert not cfg.storage.is_sqlite


def test_secret_override_from_env_var_as_plain_value_or_reference() -> None:
    env = {
        "TOWERWATCH_CAMERAS__LEFT__PASSWORD": SECRET,
        "TOWERWATCH_CAMERAS__RIGHT__PASSWORD": '{"env": "RIGHT_PW"}',
        "RIGHT_PW": SECRET + "-r",
    }
    cfg = load_config(DEMO, env=env)
    assert cfg.cameras.left.password.get_secret_value() == SECRET
    assert cfg.cameras.right.password.get_secret_value() == SECRET + "-r"


def test_secret_references_that_do_not_resolve_are_named(tmp_path: Path) -> None:
    data = demo_dict()
    data["cameras"]["left"]["password"] = {"env": "NOPE"}
    data["cameras"]["right"]["password"] = {"file": "missing.pw"}
    data["api"]["bootstrap_admin_key"] = {"vault": "x"}
    with pytest.raises(ConfigError) as info:
        config_from_dict(data, env={}, base_dir=tmp_path)
    msg = str(info.value)
    assert "cameras.left.password: environment variable NOPE is not set" in msg
    assert "cameras.right.password: cannot read secret file" in msg
    assert "api.bootstrap_admin_key: a secret is a string" in msg


def test_secrets_never_printed(tmp_path: Path) -> None:
    d = creds_dir(tmp_path)
    env = {"CREDENTIALS_DIRECTORY": str(d), "TOWERWATCH_STORAGE__DATABASE_PASSWORD": SECRET}
    cfg = load_config(EXAMPLE, env=env)
    for text in (repr(cfg), str(cfg), cfg.model_dump_json(), repr(cfg.model_dump())):
        assert SECRET not in text
        assert "**********" in text
    # Secrets in an invalid config never reach the message, nor the chained exceptions.
    bad = dict(env, TOWERWATCH_API__PORT="0", TOWERWATCH_CAMERAS__LEFT__PASSWORD=SECRET)
    bad["TOWERWATCH_STORAGE__DATABASE_URL"] = f"postgresql+psycopg://u:{SECRET}@h/db"
    with pytest.raises(ConfigError) as info:
        load_config(EXAMPLE, env=bad)
    err = info.value
    assert "api.port:" in str(err) and "storage.database_url: the URL holds a password" in str(err)
    assert err.__cause__ is None and err.__suppress_context__
    assert SECRET not in str(err) and SECRET not in repr(err) and SECRET not in repr(err.args)


def test_wrong_secret_type_does_not_echo_the_value() -> None:
    data = demo_dict()
    data["cameras"]["left"]["password"] = 123456789
    msg = errors_of(data)
    assert "cameras.left.password: Input should be a valid string" in msg
    assert "123456789" not in msg


# ---------------------------------------------------------------- thresholds


@pytest.mark.parametrize(
    ("kv", "row", "tree_m", "crane_m", "building_m", "zone_m"),
    [
        (110, 110, 4.0, 5.0, 5.0, 10.0),
        (66, 110, 4.0, 5.0, 5.0, 10.0),
        (220, 220, 4.5, 6.0, 6.0, 15.0),
        (330, 330, 5.5, 7.0, 7.0, 15.0),
        (500, 500, 7.0, 8.5, 9.0, 20.0),
    ],
)
def test_threshold_defaults_by_voltage_class(
    kv: float, row: int, tree_m: float, crane_m: float, building_m: float, zone_m: float
) -> None:
    data = demo_dict()
    data["line_voltage_kv"] = kv
    data["thresholds"] = {}
    th = config_from_dict(data, env={}).thresholds
    assert th.voltage_class_kv == row == voltage_class_for(kv)
    assert th.tree.critical.vertical_m == tree_m
    assert th.crane.critical.vertical_m == crane_m
    assert th.building.critical.vertical_m == building_m
    assert th.protection_zone_m == zone_m
    assert th.for_class("tree").notice.clearance_3d_m == zone_m
    assert th.for_class("hot-air balloon") == th.other
    assert th.other.critical.vertical_m == max(tree_m, crane_m, building_m)


def test_thresholds_overridable_per_site_and_row_selectable() -> None:
    data = demo_dict()
    data["thresholds"] = {"voltage_class_kv": 330, "tree": {"critical": {"vertical_m": 5.0}}}
    th = config_from_dict(data, env={}).thresholds
    assert th.voltage_class_kv == 330
    assert th.tree.critical.vertical_m == 5.0  # site value
    assert th.tree.critical.clearance_3d_m == 5.0  # 330 kV default
    assert th.building.critical.vertical_m == 7.0


def test_above_the_table_every_class_is_required() -> None:
    data = demo_dict()
    data["line_voltage_kv"] = 750
    data["thresholds"] = {}
    msg = errors_of(data)
    assert "thresholds.tree: Field required" in msg
    assert "thresholds.protection_zone_m: Field required" in msg
    data["thresholds"] = {"voltage_class_kv": 750}
    assert "thresholds.voltage_class_kv:" in errors_of(data)


def test_severity_from_clearances() -> None:
    th = load_config(DEMO, env={}).thresholds
    crane = th.for_class("crane")
    assert crane.severity(vertical_m=5.0, clearance_3d_m=30.0) == "critical"
    assert crane.severity(vertical_m=7.0, clearance_3d_m=30.0) == "warning"
    assert crane.severity(vertical_m=30.0, clearance_3d_m=12.0) == "notice"
    assert crane.severity(vertical_m=30.0, clearance_3d_m=30.0) is None
    assert sorted(DEFAULT_CLEARANCES_BY_KV) == [110, 220, 330, 500]


# ---------------------------------------------------------------- never another exception

KEYS = [
    "tower_id",
    "line_voltage_kv",
    "data_dir",
    "cameras",
    "left",
    "right",
    "host",
    "onvif_port",
    "isapi_port",
    "rtsp_url",
    "password",
    "env",
    "file",
    "credential",
    "views",
    "name",
    "interval_s",
    "conductors",
    "A_gcs",
    "sag_m",
    "thresholds",
    "voltage_class_kv",
    "tree",
    "critical",
    "vertical_m",
    "storage",
    "database_url",
    "api",
    "port",
    "cors_origins",
    "x",
]
scalars = (
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats()
    | st.text(max_size=12)
    | st.sampled_from(["", "sqlite:///a", "rtsp://u:p@h/", "1", "220", "onvif", "nan"])
)
toml_values = st.recursive(
    scalars,
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.dictionaries(st.sampled_from(KEYS) | st.text(max_size=6), inner, max_size=5)
    ),
    max_leaves=20,
)


def _paths(node: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix]
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, (*prefix, i))
    return out


def _check(data: Any, tmp: Path) -> None:
    try:
        result = config_from_dict(data, env={}, base_dir=tmp)
    except ConfigError:
        return
    assert isinstance(result, TowerConfig)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(st.sampled_from(KEYS) | st.text(max_size=8), toml_values, max_size=8))
def test_random_dicts_give_a_config_or_a_config_error(data: dict[str, Any]) -> None:
    _check(data, Path("/nonexistent-towerwatch-base"))


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_mutated_demo_configs_give_a_config_or_a_config_error(draw: st.DataObject) -> None:
    data = demo_dict()
    for _ in range(draw.draw(st.integers(1, 4))):
        path = draw.draw(st.sampled_from(_paths(data)[1:]))
        node: Any = data
        for key in path[:-1]:
            node = node[key]
        if draw.draw(st.booleans()) and isinstance(node, dict):
            del node[path[-1]]
        else:
            node[path[-1]] = draw.draw(toml_values)
    _check(data, Path("/nonexistent-towerwatch-base"))


def test_tooling_variables_are_not_taken_for_config_keys() -> None:
    # CI sets TOWERWATCH_REQUIRE_POSTGRES; alembic reads TOWERWATCH_DATABASE_URL
    from towerwatch.config.loader import NON_CONFIG_VARS, apply_env_overrides

    env = dict.fromkeys(NON_CONFIG_VARS, "1")
    assert apply_env_overrides({"tower_id": "t1"}, env)[0] == {"tower_id": "t1"}

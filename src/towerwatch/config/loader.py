"""`load_config`: TOML file + `TOWERWATCH_*` environment overrides -> a validated `TowerConfig`.

Environment overrides (applied after reading the file, before validation):
- `TOWERWATCH_<KEY>[__<KEY>...]=VALUE`: the path of keys below the top level, joined by double
  underscores, case-insensitive (keys are lower-cased), e.g. `TOWERWATCH_LINE_VOLTAGE_KV=330`,
  `TOWERWATCH_API__PORT=9000`, `TOWERWATCH_CAMERAS__LEFT__ISAPI_PORT=28001`,
  `TOWERWATCH_THRESHOLDS__CRANE__WARNING__VERTICAL_M=9`. A list element is addressed by its
  index: `TOWERWATCH_VIEWS__0__INTERVAL_S=60` (the index must exist in the file).
- VALUE is a string that validation converts to the field's type (`9000`, `1.5`, `true`); a
  value starting with `[` or `{` is read as JSON when it parses (`["https://a.example"]`,
  `{"env": "LEFT_PW"}`), otherwise kept as a string.
- Missing tables on the way are created. An override naming an unknown key fails validation
  like a key in the file, and the error names the variable. `TOWERWATCH_DEBUG` and
  `TOWERWATCH_CONFIG` are not config keys and are ignored.
"""

from __future__ import annotations

import json
import os
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from towerwatch.config.models import TowerConfig

ENV_PREFIX = "TOWERWATCH_"
ENV_SEPARATOR = "__"
# Variables of the tooling, not config keys (tests, CI, migrations, the CLI).
NON_CONFIG_VARS = frozenset(
    {
        "TOWERWATCH_DEBUG",
        "TOWERWATCH_CONFIG",
        "TOWERWATCH_REQUIRE_POSTGRES",
        "TOWERWATCH_TEST_PG_URL",
        "TOWERWATCH_ALEMBIC_DIR",
        "TOWERWATCH_DATABASE_URL",
    }
)


class ConfigError(ValueError):
    """The config cannot be used. The message names each key path; it never holds a secret."""

    def __init__(self, source: str, problems: list[tuple[str, str]]) -> None:
        self.source = source
        self.problems = problems
        detail = "; ".join(f"{key}: {msg}" if key else msg for key, msg in problems)
        super().__init__(f"{source}: {detail}")


def load_config(path: str | os.PathLike[str], env: Mapping[str, str] = os.environ) -> TowerConfig:
    """Read the TOML file at `path`, apply `TOWERWATCH_*` overrides from `env`, validate."""
    file = Path(path)
    try:
        with file.open("rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise ConfigError(str(file), [("", f"cannot read: {exc.strerror or exc}")]) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(file), [("", f"not valid TOML: {exc}")]) from None
    return config_from_dict(data, env=env, base_dir=file.resolve().parent, source=str(file))


def config_from_dict(
    data: Mapping[str, Any],
    env: Mapping[str, str] = os.environ,
    base_dir: Path | None = None,
    source: str = "config",
) -> TowerConfig:
    """Validate a TOML-like dict after the environment overrides; raise `ConfigError`."""
    if not isinstance(data, Mapping):
        raise ConfigError(source, [("", "the config must be a table")])
    merged, origins = apply_env_overrides(data, env, source)
    context = {"env": env, "base_dir": base_dir if base_dir is not None else Path.cwd()}
    try:
        return TowerConfig.model_validate(merged, context=context)
    except ValidationError as exc:
        problems = []
        for err in exc.errors(include_input=False, include_url=False):
            key = format_loc(err["loc"])
            origin = _origin_of(err["loc"], origins)
            msg = str(err["msg"]).removeprefix("Value error, ")
            problems.append((key, f"{msg} (from {origin})" if origin else msg))
        raise ConfigError(source, problems) from None


def format_loc(loc: tuple[int | str, ...]) -> str:
    """`("views", 0, "interval_s")` -> `views[0].interval_s`."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out


def _origin_of(loc: tuple[int | str, ...], origins: dict[tuple[str, ...], str]) -> str | None:
    parts = tuple(str(p) for p in loc)
    for n in range(len(parts), 0, -1):
        if parts[:n] in origins:
            return origins[parts[:n]]
    return None


def _env_value(raw: str) -> Any:
    if raw[:1] in ("[", "{"):
        try:
            return json.loads(raw)
        except ValueError:
            return raw
    return raw


def apply_env_overrides(
    data: Mapping[str, Any], env: Mapping[str, str], source: str = "config"
) -> tuple[dict[str, Any], dict[tuple[str, ...], str]]:
    """A deep copy of `data` with the `TOWERWATCH_*` overrides set, and each override's origin."""
    merged: dict[str, Any] = _copy(data)
    origins: dict[tuple[str, ...], str] = {}
    for name in sorted(env):
        if not name.startswith(ENV_PREFIX) or name in NON_CONFIG_VARS:
            continue
        keys = name[len(ENV_PREFIX) :].lower().split(ENV_SEPARATOR)
        if not all(keys):
            raise ConfigError(source, [("", f"{name}: empty key in the variable name")])
        node: Any = merged
        for depth, key in enumerate(keys):
            last = depth == len(keys) - 1
            if isinstance(node, list):
                if not key.isdigit() or int(key) >= len(node):
                    where = ".".join(keys[:depth]) or "config"
                    raise ConfigError(source, [("", f"{name}: {where} has no element {key}")])
                if last:
                    node[int(key)] = _env_value(env[name])
                else:
                    node = node[int(key)]
            elif isinstance(node, dict):
                if last:
                    node[key] = _env_value(env[name])
                else:
                    if key not in node:
                        node[key] = {}
                    node = node[key]
            else:
                where = ".".join(keys[:depth])
                raise ConfigError(source, [("", f"{name}: {where} is not a table")])
        origins[tuple(keys)] = name
    return merged, origins


def _copy(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {k: _copy(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_copy(v) for v in value]
    return value

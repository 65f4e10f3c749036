"""Schemathesis against the app's own OpenAPI schema, with every role's key: no 5xx, and
every answer (status code, content type, headers, body) conforms to the schema.

The app runs over a seeded database (an alarm with a snapshot, a cycle, a calibration) and a
FakeMonitor daemon, in-process over ASGI. TW_TEST_FUZZ_EXAMPLES sets the examples per
operation (default 50; each example is sent once per role). The long run and its figures are
in docs/reliability.md.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from api_fakes import (
    CURSOR_KEY,
    FakeMonitor,
    auth,
    database_copy,
    good_calibration_document,
    migrate_template,
    seed_keys,
    seed_world,
)
from hypothesis import HealthCheck, given, settings
from sqlalchemy.orm import Session, sessionmaker

from towerwatch.api import create_app
from towerwatch.storage.engine import make_engine, make_session_factory

VIEW = "span12"
EXAMPLES = int(os.environ.get("TW_TEST_FUZZ_EXAMPLES", "50"))
ROLES = ("viewer", "operator", "admin")
# Cross-field rules the schema cannot express (since <= until, exactly one of a flag's point
# and box, a survey that calibrates) rightly answer 422 to schema-valid input.
EXCLUDED_CHECKS = [schemathesis.checks.positive_data_acceptance]


@dataclass
class FuzzWorld:
    app: Any
    factory: sessionmaker[Session]
    tokens: dict[str, str]
    calls: dict[int, int]  # status code -> count, over the whole module


@pytest.fixture(scope="module")
def fuzz_world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FuzzWorld]:
    root = tmp_path_factory.mktemp("fuzz")
    template = migrate_template(tmp_path_factory.mktemp("fuzz-template"))
    with database_copy(template, root) as factory:
        tokens = seed_keys(factory)
        seed_world(factory, root / "data", VIEW, good_calibration_document(seed=8))
        monitor = FakeMonitor(factory, views=(VIEW,))
        # No failed-auth limit: the fuzzer's bad keys would otherwise lock it out (tested apart).
        app = create_app(
            factory,
            cursor_key=CURSOR_KEY,
            monitor=monitor,
            data_dir=root / "data",
            auth_failure_limit=None,
        )
        yield FuzzWorld(app, factory, tokens, {})


@pytest.fixture(scope="module")
def api_schema(fuzz_world: FuzzWorld) -> Any:
    return schemathesis.openapi.from_asgi("/openapi.json", fuzz_world.app)


def _operation_labels() -> list[str]:
    """Every operation of the schema ("GET /api/v1/alarms", ...), read at collection time
    from an app over an empty in-memory database (the schema does not depend on data)."""
    app = create_app(make_session_factory(make_engine("sqlite://")), cursor_key=CURSOR_KEY)
    paths: dict[str, dict[str, Any]] = app.openapi()["paths"]
    return [f"{method.upper()} {path}" for path, ops in paths.items() for method in ops]


@pytest.mark.parametrize("label", _operation_labels())
def test_every_role_gets_schema_conformant_answers_and_no_5xx(
    label: str, api_schema: Any, fuzz_world: FuzzWorld
) -> None:
    operation = api_schema.find_operation_by_label(label)

    # Drives hypothesis by hand: schemathesis's pytest plugin does not run on pytest 9.
    @given(case=operation.as_strategy())
    @settings(
        max_examples=EXAMPLES,
        deadline=None,
        suppress_health_check=list(HealthCheck),
        derandomize=True,  # the same cases every run: a CI failure reproduces locally
        database=None,
    )
    def check(case: Any) -> None:
        for role in ROLES:
            response = case.call_and_validate(
                headers=auth(fuzz_world.tokens[role]), excluded_checks=EXCLUDED_CHECKS
            )
            code = response.status_code
            fuzz_world.calls[code] = fuzz_world.calls.get(code, 0) + 1
            assert code < 500, response.text[:500]

    check()


def test_the_fuzzer_reached_the_routes(fuzz_world: FuzzWorld) -> None:
    """The fuzz run above sent requests and got successes as well as refusals.

    TW_TEST_FUZZ_REPORT names a JSON file that receives the status-code counts.
    """
    calls = fuzz_world.calls
    report = os.environ.get("TW_TEST_FUZZ_REPORT")
    if report:
        Path(report).write_text(json.dumps({"examples_per_operation": EXAMPLES, "calls": calls}))
    assert sum(calls.values()) >= 100, calls
    assert any(200 <= code < 300 for code in calls), calls
    assert any(code in (403, 404, 422) for code in calls), calls

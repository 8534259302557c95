"""The API app under test: a TestClient with one key per role."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from services.api.app import create_app
from services.api.settings import ApiSettings
from services.common import keys
from services.common.db import make_engine, make_session_factory


@dataclass
class Api:
    client: TestClient
    settings: ApiSettings
    admin: dict[str, str]
    operator: dict[str, str]
    mes: dict[str, str]
    mes2: dict[str, str]


def make_api(db_url: str, broker: str, data_dir: Path, **overrides: object) -> Iterator[Api]:
    settings = ApiSettings(
        database_url=db_url,
        broker_url=broker,
        data_dir=data_dir,
        run_sweeper=False,
        **overrides,  # type: ignore[arg-type]
    )
    engine = make_engine(db_url)
    headers = {}
    with make_session_factory(engine)() as session:
        for name, role in (("admin", "admin"), ("op", "operator"), ("mes", "mes"), ("mes2", "mes")):
            _, key = keys.create_key(session, name=name, role=role)
            headers[name] = {"Authorization": f"Bearer {key}"}
    engine.dispose()
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        yield Api(
            client, settings, headers["admin"], headers["op"], headers["mes"], headers["mes2"]
        )


def metric(text: str, name: str, **labels: str) -> float:
    """The sum of the samples ``name`` whose labels include ``labels`` (0 when none)."""
    total = 0.0
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.name == name and labels.items() <= sample.labels.items():
                total += sample.value
    return total

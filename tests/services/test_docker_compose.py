"""docker-compose.yml and the Dockerfile cannot run here (no Docker engine): check their
structure instead — services, commands, ports, health checks, that every ALIGNER_* variable is
a field of the settings class of the service that reads it, and that the image vendors the
dashboard's browser files, installs the wheel and gets a small build context."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import yaml

from services.api.app import create_app  # noqa: F401  (the API factory module must import)
from services.api.main import app_from_env
from services.api.settings import ApiSettings
from services.common.settings import BaseServiceSettings
from services.robot_gateway.settings import GatewaySettings
from services.worker.settings import WorkerSettings
from tests.support.build_context import dockerignore_patterns, is_dockerignored

REPO_ROOT = Path(__file__).resolve().parents[2]
COMPOSE = yaml.safe_load((REPO_ROOT / "docker-compose.yml").read_text())
SERVICES: dict[str, Any] = COMPOSE["services"]
SETTINGS = {
    "migrate": BaseServiceSettings,
    "api": ApiSettings,
    "worker": WorkerSettings,
    "robot_gateway": GatewaySettings,
}


def test_the_services_of_the_design_are_there() -> None:
    assert set(SERVICES) == {
        "postgres", "redis", "minio", "create_bucket", "migrate", "api", "worker",
        "robot_gateway", "mock_controller",
    }  # fmt: skip
    assert SERVICES["mock_controller"]["profiles"] == ["dev"]


def test_every_aligner_variable_is_a_settings_field() -> None:
    for name, cls in SETTINGS.items():
        env = SERVICES[name]["environment"]
        assert env["ALIGNER_DATABASE_URL"].startswith("postgresql+psycopg://")
        assert env["ALIGNER_BROKER_URL"].startswith("redis://redis:6379")
        assert env["ALIGNER_MODE"] == "production"
        fields = {f"ALIGNER_{field.upper()}" for field in cls.model_fields}
        unknown = {k for k in env if k.startswith("ALIGNER_")} - fields
        assert unknown == set(), f"{name}: {unknown} are not fields of {cls.__name__}"
        # Secrets come from the environment of the deployment, never from a default.
        assert env["ALIGNER_WEBHOOK_SECRET"].startswith("${ALIGNER_WEBHOOK_SECRET:?")
        assert env["ALIGNER_WEBHOOK_SECRETS_KEY"].startswith("${ALIGNER_WEBHOOK_SECRETS_KEY:?")


def test_commands_match_the_entry_points() -> None:
    assert SERVICES["migrate"]["command"] == ["aligner", "migrate"]
    assert SERVICES["migrate"]["restart"] == "no"
    api = SERVICES["api"]["command"]
    assert api[:3] == ["uvicorn", "--factory", "services.api.main:app_from_env"]
    assert callable(app_from_env)
    assert api[api.index("--port") + 1] == SERVICES["api"]["environment"]["ALIGNER_PORT"]
    assert SERVICES["api"]["ports"] == ["8000:8000"]
    worker = SERVICES["worker"]["command"]
    assert worker[:5] == ["celery", "-A", "services.worker.main", "worker", "-Q"]
    assert worker[worker.index("-Q") + 1] == "compute" and "prefork" in worker
    assert "container_name" not in SERVICES["worker"]  # scalable
    assert SERVICES["robot_gateway"]["command"][:2] == ["aligner", "gateway"]


def test_health_checks_and_start_order() -> None:
    for name in ("postgres", "redis", "minio", "api", "worker", "robot_gateway"):
        assert SERVICES[name]["healthcheck"]["test"], name
    assert "/readyz" in " ".join(SERVICES["api"]["healthcheck"]["test"])
    for name in ("api", "worker", "robot_gateway"):
        depends = SERVICES[name]["depends_on"]
        assert depends["migrate"]["condition"] == "service_completed_successfully"
        assert depends["redis"]["condition"] == "service_healthy"
        assert depends["create_bucket"]["condition"] == "service_completed_successfully"
    assert SERVICES["migrate"]["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert SERVICES["create_bucket"]["depends_on"]["minio"]["condition"] == "service_healthy"
    assert SERVICES["create_bucket"]["restart"] == "no"


def test_every_host_shares_the_s3_store_and_nothing_else() -> None:
    """API, workers and gateway share the bucket (and PostgreSQL and Redis), no volume: a worker
    on another host sees the same artifacts."""
    bucket_script = " ".join(SERVICES["create_bucket"]["entrypoint"])
    for name in ("api", "worker", "robot_gateway"):
        env = SERVICES[name]["environment"]
        settings = SETTINGS[name](
            **{k.removeprefix("ALIGNER_").lower(): v for k, v in env.items()
               if k in ("ALIGNER_ARTIFACT_STORE", "ALIGNER_S3_ENDPOINT_URL")},
            webhook_secret="x",
        )  # fmt: skip
        assert settings.artifact_store == "s3://aligner-artifacts/jobs"
        assert env["ALIGNER_S3_ENDPOINT_URL"] == "http://minio:9000"
        assert "volumes" not in SERVICES[name], name
        # credentials from the deployment's environment, never a default in the file
        assert env["AWS_ACCESS_KEY_ID"].startswith("${S3_ACCESS_KEY:?")
        assert env["AWS_SECRET_ACCESS_KEY"].startswith("${S3_SECRET_KEY:?")
    assert "mb --ignore-existing store/aligner-artifacts" in bucket_script
    assert SERVICES["minio"]["environment"]["MINIO_ROOT_PASSWORD"].startswith("${S3_SECRET_KEY:?")
    assert "objects:/data" in SERVICES["minio"]["volumes"]
    for name in ("minio", "create_bucket"):
        assert ":RELEASE." in SERVICES[name]["image"], f"{name}: pin the image"
    assert (REPO_ROOT / "Dockerfile").exists()


def test_each_container_shares_its_metrics_on_a_fresh_tmpfs_and_serves_them() -> None:
    """The processes of a container (two uvicorn workers, a Celery pool) add up their metrics
    in PROMETHEUS_MULTIPROC_DIR; a tmpfs there is empty at every start, as the directory must
    be. The worker and the gateway have no API: their main process serves /metrics."""
    for name in ("api", "worker", "robot_gateway"):
        service = SERVICES[name]
        directory = service["environment"]["PROMETHEUS_MULTIPROC_DIR"]
        assert directory in service["tmpfs"], name
    for name in ("worker", "robot_gateway"):
        env = SERVICES[name]["environment"]
        settings = SETTINGS[name](
            metrics_host=env["ALIGNER_METRICS_HOST"], metrics_port=env["ALIGNER_METRICS_PORT"],
            webhook_secret="x",
        )  # fmt: skip
        assert settings.metrics_port == 9100 and settings.metrics_host == "0.0.0.0"
    assert "ALIGNER_METRICS_PORT" not in SERVICES["api"]["environment"]  # it has /metrics


def dockerfile_stages() -> dict[str, list[tuple[str, str]]]:
    """Stage name (``final`` for the unnamed last one) -> its (instruction, arguments)."""
    text = (REPO_ROOT / "Dockerfile").read_text().replace("\\\n", " ")
    stages: dict[str, list[tuple[str, str]]] = {}
    current: list[tuple[str, str]] = []
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        instruction, _, rest = line.partition(" ")
        if instruction.upper() == "FROM":
            words = rest.split()
            name = words[2] if len(words) == 3 and words[1].upper() == "AS" else "final"
            current = stages.setdefault(name, [])
        current.append((instruction.upper(), rest.strip()))
    return stages


def test_the_image_vendors_the_static_files_and_installs_the_wheel() -> None:
    stages = dockerfile_stages()
    assert list(stages)[-1] == "final"
    [static] = [n for n, s in stages.items() if ("RUN", "scripts/vendor_static.sh --force") in s]
    assert any(i == "COPY" and "package-lock.json" in a for i, a in stages[static])
    vendor = "services/api/static/vendor"
    [wheel] = [n for n, s in stages.items() if any(a.startswith("pip wheel") for _, a in s)]
    assert ("COPY", f"--from={static} /src/{vendor} {vendor}") in stages[wheel]
    # Every package the wheel is built from is in the wheel stage.
    find = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    copied = {a.split()[0] for i, a in stages[wheel] if i == "COPY" and "--from" not in a}
    assert {p.rstrip("*") for p in find["packages"]["find"]["include"]} <= copied
    final = stages["final"]
    assert ("COPY", f"--from={wheel} /wheels /wheels") in final
    installs = [a for i, a in final if i == "RUN" and "pip install" in a]
    assert len(installs) == 1 and ".whl" in installs[0] and " -e " not in installs[0]
    assert ("USER", "aligner") in final
    # What the stages copy from the checkout is there and not left out of the context.
    for instruction, args in (step for stage in stages.values() for step in stage):
        if instruction == "COPY" and not args.startswith("--from"):
            for source in args.split()[:-1]:
                assert (REPO_ROOT / source).exists(), source
                assert not is_dockerignored(source), source


def test_the_build_context_leaves_out_what_a_checkout_accumulates() -> None:
    patterns = dockerignore_patterns()
    for path in (".venv", ".git", "node_modules", "out", "data", ".mypy_cache", ".ruff_cache",
                 ".pytest_cache", "services/api/static/vendor", "services/api/__pycache__",
                 "aligner_cam.egg-info", "build"):  # fmt: skip
        assert is_dockerignored(path, patterns), path
    for path in ("services/api/static/viewer.js", "migrations/versions", "pyproject.toml"):
        assert not is_dockerignored(path, patterns), path

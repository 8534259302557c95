"""`aligner migrate | keys create | keys rotate-webhook-secret | cells add` on one --data-dir, as
a cell is set up by script."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from sqlalchemy import select

from services.common.db import make_engine, make_session_factory
from services.common.models import ApiKey, Cell
from tests.support.processes import REPO_ROOT, service_env

DEFAULT_CELL = REPO_ROOT / "examples" / "cells" / "default.toml"


def aligner(*argv: str, **env: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "aligner_cli", *argv],
        cwd=REPO_ROOT, env=service_env(**env), capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def test_commands_share_one_embedded_database(tmp_path: Path) -> None:
    data = str(tmp_path / "d")
    migrated = aligner("migrate", "--data-dir", data)
    assert migrated.returncode == 0, migrated.stderr
    assert "database at head" in migrated.stdout
    created = aligner("keys", "create", "--role", "operator", "--name", "ann", "--data-dir", data)
    assert created.returncode == 0, created.stderr
    key = created.stdout.strip()
    assert key.startswith("alk_") and "shown only once" in created.stderr
    added = aligner("cells", "add", "cell-a", str(DEFAULT_CELL), "--data-dir", data)
    assert added.returncode == 0 and "added cell cell-a" in added.stdout, added.stderr
    engine = make_engine(f"sqlite:///{tmp_path / 'd' / 'aligner.db'}")
    with make_session_factory(engine)() as session:
        row = session.scalars(select(ApiKey)).one()
        assert (row.name, row.role) == ("ann", "operator")
        assert key.split("_", 2)[2] not in row.secret_sha256
        assert session.scalars(select(Cell.name)).all() == ["cell-a"]
    engine.dispose()


def test_bad_input_is_one_clear_line_and_exit_2(tmp_path: Path) -> None:
    data = str(tmp_path / "d")
    bad_role = aligner("keys", "create", "--role", "root", "--name", "x", "--data-dir", data)
    assert bad_role.returncode == 2 and "invalid choice: 'root'" in bad_role.stderr
    missing = aligner("cells", "add", "cell-a", str(tmp_path / "nope.toml"), "--data-dir", data)
    assert missing.returncode == 2
    assert missing.stderr.startswith("aligner: error: cannot read cell profile")
    broken = tmp_path / "broken.toml"
    broken.write_text(DEFAULT_CELL.read_text().replace('name = "default"', 'name = ""', 1))
    invalid = aligner("cells", "add", "cell-b", str(broken), "--data-dir", data)
    assert invalid.returncode == 2 and invalid.stderr.startswith("aligner: error:")
    assert len(invalid.stderr.strip().splitlines()) == 1


def test_keys_get_a_webhook_secret_and_rotate_it_with_an_overlap(tmp_path: Path) -> None:
    data = str(tmp_path / "d")
    created = aligner("keys", "create", "--role", "mes", "--name", "mes-1", "--json",
                      "--data-dir", data)  # fmt: skip
    assert created.returncode == 0, created.stderr
    made = json.loads(created.stdout)
    assert made["key"].startswith("alk_") and made["webhook_secret"].startswith("whsec_")
    rotated = aligner("keys", "rotate-webhook-secret", made["id"], "--data-dir", data)
    assert rotated.returncode == 0, rotated.stderr
    new_secret = rotated.stdout.strip()
    assert new_secret.startswith("whsec_") and new_secret != made["webhook_secret"]
    again = aligner("keys", "rotate-webhook-secret", made["id"], "--data-dir", data)
    assert again.returncode == 2 and "rotation is in progress" in again.stderr
    engine = make_engine(f"sqlite:///{tmp_path / 'd' / 'aligner.db'}")
    with make_session_factory(engine)() as session:
        row = session.get(ApiKey, made["id"])
        assert row is not None and row.webhook_rotation_started_at is not None
        for secret in (made["webhook_secret"], new_secret):  # sealed, never in clear
            assert secret.removeprefix("whsec_") not in str(row.webhook_secret_sealed)
            assert secret.removeprefix("whsec_") not in str(row.webhook_previous_secret_sealed)
    finished = aligner("keys", "rotate-webhook-secret", made["id"], "--finish", "--data-dir", data)
    assert finished.returncode == 0 and "new secret only" in finished.stderr
    unknown = aligner("keys", "rotate-webhook-secret", "nope", "--data-dir", data)
    assert unknown.returncode == 2 and "no key nope" in unknown.stderr
    engine.dispose()


def test_serve_refuses_a_published_dev_secret_beyond_loopback(tmp_path: Path) -> None:
    from services.api.settings import DEV_SESSION_SECRET
    from services.common.settings import DEV_WEBHOOK_SECRET

    data = str(tmp_path / "d")
    for variable, published in (
        ("ALIGNER_SESSION_SECRET", DEV_SESSION_SECRET),
        ("ALIGNER_WEBHOOK_SECRET", DEV_WEBHOOK_SECRET),
    ):
        refused = aligner(
            "serve", "--host", "0.0.0.0", "--port", "1", "--data-dir", data, **{variable: published}
        )
        assert refused.returncode == 2, refused.stderr
        last = refused.stderr.strip().splitlines()[-1]
        assert last.startswith(f"aligner: error: {variable} is the published")
        assert "0.0.0.0" in refused.stderr and "Traceback" not in refused.stderr
    assert not (tmp_path / "d" / "aligner.db").exists()  # refused before anything started

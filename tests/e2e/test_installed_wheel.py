"""The product as a wheel: built from what the image's build context holds (the checkout less
.dockerignore, the vendored browser files added as the Dockerfile does), installed
(``--no-deps``) into a fresh venv that shares the suite's dependencies but not its editable
install, and run from a directory outside the checkout: ``aligner --version``, ``migrate``,
``serve``, and one real job over HTTP with the installed client, to ``done``."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import httpx

from tests.support.build_context import copy_build_context
from tests.support.processes import Service, write_case

VENDOR = Path("services/api/static/vendor")


def build_wheel(vendor: Path, tmp_path: Path) -> Path:
    context = copy_build_context(tmp_path / "context")
    assert not (context / ".venv").exists() and not (context / VENDOR).exists()
    shutil.copytree(vendor, context / VENDOR)  # the Dockerfile's COPY --from=static
    built = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path / "dist"),
         str(context)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert built.returncode == 0, built.stdout + built.stderr
    [wheel] = (tmp_path / "dist").glob("aligner_cam-*.whl")
    return wheel


def fresh_venv(wheel: Path, tmp_path: Path) -> Path:
    """A venv with only the wheel installed; the dependencies come from the suite's
    site-packages through a .pth line, which (unlike a site directory) runs none of that
    directory's own .pth files: the editable install's path hook stays out."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    shared = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (Path(site) / "suite_dependencies.pth").write_text("\n".join(sorted(shared)) + "\n")
    installed = subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps",
         "--no-index", "-q", str(wheel)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert installed.returncode == 0, installed.stdout + installed.stderr
    return venv


def test_the_wheel_installs_migrates_serves_and_runs_a_job(
    vendored_static: Path, dental_dir: Path, tmp_path: Path
) -> None:
    venv = fresh_venv(build_wheel(vendored_static, tmp_path), tmp_path)
    elsewhere = tmp_path / "elsewhere"  # no checkout here: nothing found relative to the cwd
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ALIGNER_", "PYTHON"))}
    env["PATH"] = f"{venv / 'bin'}:{env.get('PATH', '/usr/bin:/bin')}"
    aligner = str(venv / "bin" / "aligner")

    where = subprocess.run(
        [str(venv / "bin" / "python"), "-c",
         "import json, services, migrations, aligner_cli; print(json.dumps("
         "[m.__file__ for m in (services, migrations, aligner_cli)]))"],
        cwd=elsewhere, env=env, capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    for module_file in json.loads(where):
        assert Path(module_file).is_relative_to(venv), module_file
    version = subprocess.run(
        [aligner, "--version"], cwd=elsewhere, env=env, capture_output=True, text=True
    )
    assert version.returncode == 0 and version.stdout.strip() == "aligner 0.1.0", version

    service = Service(
        data_dir=tmp_path / "data", log_path=tmp_path / "serve.log", env=env, argv=[aligner],
        cwd=elsewhere,
    )  # fmt: skip
    assert "database at head" in service.aligner("migrate").stdout
    model, curve = write_case(dental_dir / "iosseg_003_upper.ply", tmp_path / "case", seed=3)
    service.start()
    try:
        job = subprocess.run(
            [aligner, "jobs", "submit", str(model), str(curve), "--order-id", "WHEEL-1",
             "--case-id", "iosseg_003", "--arch", "upper", "--stage", "2", "--wait", "--json",
             "--url", service.base_url, "--key", service.key, "--timeout", "300"],
            cwd=elsewhere, env=env, capture_output=True, text=True, timeout=360,
        )  # fmt: skip
        assert job.returncode == 0, job.stderr + service.log(tail=6000)
        assert json.loads(job.stdout)["state"] == "done"
        # The dashboard's pages and its vendored 3D viewer come from the installed package.
        with httpx.Client(base_url=service.base_url, timeout=30) as client:
            three = client.get("/static/vendor/three/three.module.js")
            assert three.status_code == 200 and len(three.content) > 100_000
            assert client.get("/login").status_code == 200
    finally:
        service.stop()
    assert service.leftovers == []

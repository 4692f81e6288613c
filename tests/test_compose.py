"""docker-compose.yml: valid against the Compose Specification, every setting listed, CPU by default."""

import shutil
import subprocess
import sys
from pathlib import Path

import yaml

from generator.settings import GeneratorSettings

ROOT = Path(__file__).resolve().parents[1]


def test_compose_files_validate_against_the_compose_spec() -> None:
    exe = shutil.which("check-jsonschema") or str(Path(sys.executable).parent / "check-jsonschema")
    r = subprocess.run(
        [exe, "--builtin-schema", "vendor.compose-spec", "docker-compose.yml", "docker-compose.gpu.yml", "docker-compose.curve.yml"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr


def test_every_generator_setting_is_an_environment_variable_in_the_file() -> None:
    doc = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    for service in ("generator", "preview"):
        env = doc["services"][service]["environment"]
        for name in GeneratorSettings.model_fields:
            assert f"HINTED_{name.upper()}" in env, (service, name)


def test_every_trainer_setting_is_an_environment_variable_and_no_flag_is_interpolated() -> None:
    from trainer.settings import TrainerSettings

    svc = yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]["trainer"]
    for name in TrainerSettings.model_fields:
        assert f"HINTED_TRAINER_{name.upper()}" in svc["environment"], name
    assert svc["command"] == ["hinted-train"]


def test_default_compose_runs_on_a_cpu_host_and_the_override_reserves_a_gpu() -> None:
    base = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    assert "resources" not in base["services"]["trainer"].get("deploy", {})
    gpu = yaml.safe_load((ROOT / "docker-compose.gpu.yml").read_text())
    devices = gpu["services"]["trainer"]["deploy"]["resources"]["reservations"]["devices"]
    assert devices[0]["capabilities"] == ["gpu"]
    # replicas connect to the trainer, which binds; the preview is published on loopback only
    assert (
        base["services"]["generator"]["environment"]["HINTED_STREAM_ADDRESS"]
        == "${HINTED_STREAM_ADDRESS:-tcp://trainer:5555}"
    )
    assert base["services"]["preview"]["ports"][0].startswith("127.0.0.1:")

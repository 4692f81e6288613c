"""The house's structure, by construction: protocols <- generator, protocols <- trainer, and
nothing between the two; orchestration above both. Each side imports and runs with the other
side's dependencies blocked, and --help never waits for torch."""

from __future__ import annotations

import ast
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# a meta-path finder that makes the named top-level modules unimportable, as if not installed
BLOCK = """
import importlib.abc, sys
BLOCKED = {blocked!r}
class _Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {{name!r}} (blocked)", name=name)
        return None
sys.meta_path.insert(0, _Block())
"""


def run_blocked(blocked: set[str], code: str) -> subprocess.CompletedProcess[str]:
    script = BLOCK.format(blocked=sorted(blocked)) + textwrap.dedent(code)
    return subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=300
    )


def modules(package: str) -> list[str]:
    return sorted(
        ".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
        for p in (ROOT / package).rglob("*.py")
    )


def imported(path: Path) -> set[str]:
    """The top-level names a module imports, at module level or inside functions."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize(
    ("package", "forbidden"),
    [
        ("protocols", {"generator", "trainer", "orchestration", "torch", "rasterio", "cv2"}),
        ("generator", {"trainer", "orchestration", "torch", "torchvision"}),
        ("trainer", {"generator", "orchestration", "rasterio", "cv2", "fastapi", "uvicorn"}),
    ],
)
def test_no_arrow_between_the_sides(package: str, forbidden: set[str]) -> None:
    for path in sorted((ROOT / package).rglob("*.py")):
        bad = imported(path) & forbidden
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


@pytest.mark.slow
def test_the_generator_imports_and_runs_without_torch(tmp_path: Path) -> None:
    r = run_blocked(
        {"torch", "torchvision", "trainer"},
        f"""
        import importlib
        for m in {modules("generator") + modules("protocols")!r}:
            importlib.import_module(m)
        from generator.cli import main
        assert main(["scenes", "--synthetic-size", "256", "--cache-dir", {str(tmp_path)!r}]) == 0
        assert "torch" not in sys.modules
        """,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "region synthetic: 256 x 256 px" in r.stdout


# HTTP faces of the trainer side, and the request bounds both services use
# (protocols/serving.py): imported only to serve, where FastAPI must be installed
# (``hinted-locate serve`` says so in one line without it, tests/test_extras.py)
SERVED = {"orchestration.locate_api", "protocols.serving"}
# answers checked against the map (orchestration/mapcheck.py): the generator's renderer and
# the trainer's hypotheses together, imported only where both sides are installed
BOTH_SIDES = {"orchestration.mapcheck"}


@pytest.mark.slow
def test_the_trainer_imports_and_runs_without_the_generator() -> None:
    r = run_blocked(
        {"generator", "rasterio", "cv2", "fastapi", "uvicorn", "starlette"},
        f"""
        import importlib
        for m in {[m for m in modules("trainer") + modules("orchestration") + modules("protocols") if m not in SERVED | BOTH_SIDES]!r}:
            importlib.import_module(m)
        import torch
        from trainer.data.stream import BatchDataset, BatchSource, LocalSource
        from trainer.train import TrainConfig
        from orchestration.experiment.cli import main
        assert main(["table", "results/oscd-pisa", "--check"]) == 0
        """,
    )
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.slow
def test_a_script_without_its_extra_says_which_to_install() -> None:
    r = run_blocked(
        {"torch"},
        """
        from orchestration.entry import hinted_train
        raise SystemExit(hinted_train())
        """,
    )
    assert r.returncode == 1
    assert r.stderr.strip().splitlines() == [
        "hinted-train: needs the [trainer] extra (no module 'torch' here): "
        "pip install 'hinted-networks[trainer]'"
    ]
    r = run_blocked(
        {"httpx"},
        """
        import sys
        from orchestration.entry import sentinel_fetch
        sys.argv = ["sentinel-fetch", "--help"]
        raise SystemExit(sentinel_fetch())
        """,
    )
    assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1
    assert "needs the [fetch] extra (no module 'httpx' here)" in r.stderr


@pytest.mark.slow
@pytest.mark.parametrize(
    ("script", "argv"),
    [
        ("hinted_train", ["--help"]),
        ("hinted_eval", ["--help"]),
        ("hinted_farm", ["up", "--help"]),
        ("hinted_experiment", ["run", "--help"]),
        ("hinted_train", ["--steps", "zero", "--out", "x"]),
    ],
)
def test_help_and_bad_values_answer_before_torch_loads(script: str, argv: list[str]) -> None:
    r = run_blocked(
        set(),
        f"""
        import sys
        from orchestration import entry
        sys.argv = ["prog", *{argv!r}]
        try:
            getattr(entry, {script!r})()
        except SystemExit as e:
            code = e.code
        assert "torch" not in sys.modules, "torch was imported"
        raise SystemExit(code)
        """,
    )
    if "--help" in argv:
        assert r.returncode == 0, r.stderr
        assert "usage:" in r.stdout
    else:
        assert r.returncode == 2
        assert r.stderr.strip().splitlines() == [
            "hinted-train: --steps: Input should be a valid integer, unable to parse string as "
            "an integer, got 'zero'"
        ]

"""The console scripts: each imports its command only when run, and says in one line which
extra to install when a part of the project it needs is missing.

Every extra installs every script (a wheel's scripts cannot depend on its extras), so a
``[generator]``-only install has ``hinted-train`` too; run there, it says to install
``[trainer]`` rather than ending in a ``ModuleNotFoundError`` traceback.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable

# the module each extra's scripts cannot run without (top-level names)
EXTRAS: dict[str, tuple[str, ...]] = {
    "generator": ("rasterio", "cv2", "zmq", "fastapi", "uvicorn", "pydantic_settings", "yaml"),
    "trainer": ("torch", "torchvision", "zmq", "pydantic_settings", "yaml"),
    "fetch": ("httpx", "sentinelsat", "blake3", "yaml", "tqdm"),
}
PACKAGE = "hinted-networks"


def _run(script: str, target: str, extras: tuple[str, ...]) -> Callable[[], int]:
    def main() -> int:
        module, _, func = target.partition(":")
        try:
            command = getattr(importlib.import_module(module), func)
        except ModuleNotFoundError as e:
            top = (e.name or "").split(".")[0]
            need = [x for x in extras if top in EXTRAS[x]] or list(extras)
            spec = ",".join(need)
            print(
                f"{script}: needs the [{spec}] extra (no module {top!r} here): "
                f"pip install '{PACKAGE}[{spec}]'",
                file=sys.stderr,
            )
            return 1
        return int(command() or 0)

    main.__name__ = script.replace("-", "_")
    return main


hinted_generator = _run("hinted-generator", "generator.cli:main", ("generator",))
hinted_crops = _run("hinted-crops", "generator.crops:main", ("generator",))
sentinel_fetch = _run("sentinel-fetch", "generator.fetch.cli:main", ("fetch", "generator"))
hinted_train = _run("hinted-train", "orchestration.train:train_main", ("trainer",))
hinted_eval = _run("hinted-eval", "orchestration.train:eval_main", ("trainer",))
hinted_farm = _run("hinted-farm", "orchestration.farm:main", ("trainer", "generator"))
hinted_experiment = _run(
    "hinted-experiment", "orchestration.experiment.cli:main", ("trainer", "generator")
)

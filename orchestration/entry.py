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

from protocols.extras import install_hint
from protocols.extras import missing as _missing


def _say(script: str, extra: str, module: str) -> int:
    print(
        f"{script}: needs the [{extra}] extra (no module {module!r} here): {install_hint(extra)}",
        file=sys.stderr,
    )
    return 1


def _run(script: str, target: str, extras: tuple[str, ...]) -> Callable[[], int]:
    """A script that needs every extra of ``extras`` (checked before anything loads)."""

    def main() -> int:
        if (gap := _missing(extras)) is not None:
            return _say(script, *gap)
        module, _, func = target.partition(":")
        try:
            command = getattr(importlib.import_module(module), func)
        except ModuleNotFoundError as e:  # a dependency the table above does not list
            top = (e.name or "").split(".")[0]
            return _say(script, ",".join(extras), top)
        return int(command() or 0)

    main.__name__ = script.replace("-", "_")
    return main


hinted_generator = _run("hinted-generator", "generator.cli:main", ("generator",))
hinted_crops = _run("hinted-crops", "generator.crops:main", ("generator",))
sentinel_fetch = _run("sentinel-fetch", "generator.fetch.cli:main", ("fetch", "generator"))
hinted_train = _run("hinted-train", "orchestration.train_cli:train_main", ("trainer",))
hinted_eval = _run("hinted-eval", "orchestration.train_cli:eval_main", ("trainer",))
hinted_farm = _run("hinted-farm", "orchestration.farm:main", ("trainer", "generator"))
# run and sweep start local generators (and say so when they cannot); table and merge need none
hinted_experiment = _run("hinted-experiment", "orchestration.experiment.cli:main", ("trainer",))
# `hinted-locate serve` also needs FastAPI and uvicorn (it says so); lat/lon needs rasterio
hinted_locate = _run("hinted-locate", "orchestration.locate_cli:main", ("trainer",))

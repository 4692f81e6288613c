"""What each extra installs, in one place: pyproject's extras list these distributions (a test
holds the two equal), the console scripts name the extra to install when one of these modules
is missing, and the local generator processes check the generator's before they start.

No imports beyond the standard library: this is read before anything else can be.
"""

from __future__ import annotations

import importlib.util

PACKAGE = "hinted-networks"

# extra -> (distribution as pyproject names it, top-level module it installs); another extra
# of this package by its name in brackets
EXTRAS: dict[str, tuple[tuple[str, str], ...]] = {
    "generator": (
        ("rasterio", "rasterio"),
        ("opencv-python-headless", "cv2"),
        ("pyzmq", "zmq"),
        ("fastapi", "fastapi"),
        ("uvicorn", "uvicorn"),
        ("pydantic-settings", "pydantic_settings"),
        ("pyyaml", "yaml"),
    ),
    "trainer": (
        ("torch", "torch"),
        ("torchvision", "torchvision"),
        ("pyzmq", "zmq"),
        ("pydantic-settings", "pydantic_settings"),
        ("pyyaml", "yaml"),
        ("matplotlib", "matplotlib"),
        ("tqdm", "tqdm"),
        ("pillow", "PIL"),
    ),
    "tensorboard": (("[trainer]", ""), ("tensorboard", "tensorboard")),
    "fetch": (
        ("[generator]", ""),
        ("httpx", "httpx"),
        ("sentinelsat", "sentinelsat"),
        ("tqdm", "tqdm"),
        ("blake3", "blake3"),
        ("pyyaml", "yaml"),
    ),
}
# not needed to start: the small CNN trains without torchvision (a CPU-only torch with no
# matching torchvision build, as in a CPU trainer image), and its backbones say so
OPTIONAL = frozenset({"torchvision"})


def modules(extra: str) -> list[str]:
    """The top-level modules ``extra`` must have installed for its commands to start (those of
    the extras it includes first)."""
    out: list[str] = []
    for dist, module in EXTRAS[extra]:
        if dist.startswith("["):
            out += [m for m in modules(dist.strip("[]")) if m not in out]
        elif module not in OPTIONAL and module not in out:
            out.append(module)
    return out


def missing(extras: tuple[str, ...]) -> tuple[str, str] | None:
    """(extra, module) of the first module one of ``extras`` needs that is not installed."""
    for extra in extras:
        for module in modules(extra):
            try:
                found = importlib.util.find_spec(module) is not None
            except (ImportError, ValueError):
                found = False
            if not found:
                return extra, module
    return None


def install_hint(extra: str) -> str:
    return f"pip install '{PACKAGE}[{extra}]'"

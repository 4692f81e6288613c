"""MkDocs hooks (``hooks:`` in mkdocs.yml): pages generated at build time, so they cannot
drift from what they describe.

- ``settings.md``: every setting of the generator, the trainer and the experiment config,
  from the pydantic models' fields (name, flag, environment variable, default, description).
- ``results.md`` and ``benchmarks.md``: RESULTS.md and benchmarks/README.md as they are in
  the repository (one hand-edited file each; the site renders it, never a copy), with each
  ``<!-- figures: NAME -->`` marker of the benchmarks page replaced by the figures that
  benchmark last wrote (``benchmarks/results/NAME.json``, ``benchmarks/record.py``).
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path
from typing import Any

from mkdocs.structure.files import File, Files

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the packages, from the checkout the site documents


def _default(field: Any) -> str:
    if field.is_required():
        return "required"
    d = field.default
    if d is None or d == ():
        return "—"
    if hasattr(d, "model_dump"):
        return "(a section)"
    text = ", ".join(map(str, d)) if isinstance(d, tuple | list) else str(d)
    return f"`{text}`" if text else "`''`"


def _table(model: Any, env_prefix: str | None, flags: bool = True) -> str:
    rows = ["| setting | default | what it is |", "|---|---|---|"]
    for name, field in model.model_fields.items():
        if field.exclude:
            continue
        names = [f"`{name}`"]
        if flags:
            names.append(f"`--{name.replace('_', '-')}`")
        if env_prefix:
            names.append(f"`{env_prefix}{name.upper()}`")
        what = (field.description or "").replace("|", "\\|").replace("\n", " ")
        rows.append(f"| {'<br>'.join(names)} | {_default(field)} | {what} |")
    return "\n".join(rows)


def settings_page() -> str:
    from generator.settings import ENV_PREFIX as GEN_PREFIX
    from generator.settings import GeneratorSettings
    from orchestration.experiment.config import ExperimentConfig
    from trainer.settings import ENV_PREFIX as TRAIN_PREFIX
    from trainer.settings import TrainerSettings

    return "\n\n".join(
        [
            "# Settings reference",
            "Generated from the settings models when the site is built "
            "(`docs/hooks.py`): each setting's name, its flag, its environment variable, its "
            "default and its description are the code's own. A setting is read from a "
            "`--config` file, then the environment, then the flag, the later winning "
            "(`protocols/settings.py`).",
            "## The generator (`hinted-generator`, `hinted-crops`)",
            "`generator/settings.py`'s `GeneratorSettings`. Each command reads the settings "
            "it uses; an altitude is two numbers or a preset name.",
            _table(GeneratorSettings, GEN_PREFIX),
            "## The trainer (`hinted-train`, `hinted-eval`)",
            "`trainer/settings.py`'s `TrainerSettings`: the run's fields are "
            "`trainer/config.py`'s (one name and default each, as recorded in the "
            "checkpoint), and the rest say where the run lives and how this process runs it.",
            _table(TrainerSettings, TRAIN_PREFIX),
            "## An experiment config (`hinted-experiment run FILE`)",
            "`orchestration/experiment/config.py`'s `ExperimentConfig`: the keys of the YAML "
            "file (no flags nor variables: the file is the record of the run).",
            _table(ExperimentConfig, None, flags=False),
        ]
    )


def _repository_page(path: str) -> str:
    """A repository file as a page, as it is."""
    return (ROOT / path).read_text()


FIGURES = re.compile(r"<!-- figures: ([\w-]+) -->")


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:,.2f}".rstrip("0").rstrip(".") if abs(v) < 100 else f"{v:,.0f}"
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, dict):
        return ", ".join(f"{k} {_cell(x)}" for k, x in v.items())
    return str(v)


def figures_section(name: str) -> str:
    """A benchmark's last figures as Markdown: when, what ran, on what machine, and its
    tables and named values (benchmarks/results/NAME.json, as the benchmark wrote it)."""
    path = ROOT / "benchmarks" / "results" / f"{name}.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no figures; run benchmarks/{name}.py to write them")
    r = json.loads(path.read_text())
    m = r["machine"]
    versions = ", ".join(f"{k} {v}" for k, v in m["versions"].items())
    out = [
        f"Written by `{r['command']}` on {r['date']} (`benchmarks/results/{name}.json`).",
        "",
        f"Machine: {m['cpu']}, {m['cores']} cores, {m['memory_gib']} GiB; native bfloat16: "
        f"{_cell(m['bfloat16']).replace(' native', '')}; {versions}. The 1-minute load "
        f"average as it began: {m['load_average_1min']} (at or above the cores' count, "
        "something else was running and its rates are not comparable).",
    ]
    for t in r["tables"]:
        out += ["", f"**{t['title']}**", "", "| " + " | ".join(t["columns"]) + " |"]
        out.append(
            "|" + "|".join("---" if i == 0 else "---:" for i in range(len(t["columns"]))) + "|"
        )
        out += ["| " + " | ".join(_cell(v) for v in row) + " |" for row in t["rows"]]
    if r["figures"]:
        out += ["", "| figure | value |", "|---|---:|"]
        out += [f"| `{k}` | {_cell(v)} |" for k, v in r["figures"].items()]
    return "\n".join(out)


def benchmarks_page() -> str:
    """benchmarks/README.md with each figures marker replaced by that benchmark's figures."""
    return FIGURES.sub(lambda m: figures_section(m[1]), _repository_page("benchmarks/README.md"))


PACKAGES = {
    "protocols": "What the generator and the trainer agree on: poses, cameras, frames, settings.",
    "generator": "Scenes, the cache, the camera, the renderer, the stream, the preview.",
    "trainer": "Models, hints and refinement, the loss, training, evaluation, localization.",
    "orchestration": "The commands: hinted-train, hinted-farm, hinted-experiment, hinted-locate.",
}


def reference_page(package: str) -> str:
    """One package's API reference: every module's docstrings (mkdocstrings), found here so
    that a module added or moved is listed without editing a page."""
    modules = sorted(
        p.relative_to(ROOT).with_suffix("").as_posix().replace("/", ".")
        for p in (ROOT / package).rglob("*.py")
        if p.name != "__init__.py"
    )
    parts = [f"# `{package}`", PACKAGES[package]]
    parts += [f"::: {m}\n    options:\n      heading_level: 2" for m in modules]
    return "\n\n".join(parts)


def on_files(files: Files, config: Any) -> Files:
    for uri, content in (
        *((f"reference/{p}.md", reference_page(p)) for p in PACKAGES),
        ("settings.md", settings_page()),
        ("results.md", _repository_page("RESULTS.md")),
        ("benchmarks.md", benchmarks_page()),
    ):
        files.append(File.generated(config, uri, content=content))
    return files

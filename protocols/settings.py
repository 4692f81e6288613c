"""The settings machinery every command shares: defaults < config file < environment < flags.

Each service has one ``pydantic_settings.BaseSettings`` class with an environment prefix
(``HINTED_`` for the generator, ``HINTED_TRAINER_`` for the trainer), so a compose file
lists variables, and every field is also a ``--flag`` of the same name. This module turns
such a class into argparse flags (help with the default, the choices and the variable),
loads it from the four layers, and says a bad value in one line naming the setting.

argparse rather than pydantic-settings' own CLI source: the commands' flags predate it and
take tuples as space-separated values (``--altitude 1000 2000``), which that source spells
as JSON or repeated flags; keeping argparse keeps every documented command line working.
Needs pydantic-settings (and PyYAML for config files); nothing here touches a socket.
"""

from __future__ import annotations

import argparse
import enum
import json
import logging
import os
import typing
from collections.abc import Iterable
from pathlib import Path
from typing import Any, TypeVar

from pydantic import ValidationError
from pydantic_settings import (
    BaseSettings,
    InitSettingsSource,
    PydanticBaseSettingsSource,
    YamlConfigSettingsSource,
)

S = TypeVar("S", bound=BaseSettings)
log = logging.getLogger("hinted.settings")


class SettingsError(ValueError):
    """A bad setting: the message is one line naming it, where it came from and the fix."""


class OlderNames(YamlConfigSettingsSource):
    """A YAML or JSON config file whose keys may be a setting's older name."""

    def __init__(self, settings_cls: type[BaseSettings], path: Path) -> None:
        self._cls, self._path = settings_cls, path
        super().__init__(settings_cls, yaml_file=path)

    def _read_files(self, files: Any, deep_merge: bool = False) -> dict[str, Any]:
        return _older_names(self._cls, super()._read_files(files, deep_merge), str(self._path))


def listish(v: Any) -> Any:
    """A list setting from the environment: '[a, b]' (JSON) or 'a,b'; real lists pass."""
    if not isinstance(v, str):
        return v
    text = v.strip()
    if text.startswith("["):
        try:
            return json.loads(text)
        except json.JSONDecodeError:
            text = text.strip("[]")
    return [x.strip() for x in text.split(",") if x.strip()]


def env_name(cls: type[BaseSettings], field: str) -> str:
    return (str(cls.model_config.get("env_prefix", "")) + field).upper()


def flag_name(field: str) -> str:
    return "--" + field.replace("_", "-")


def _choices(ann: Any) -> list[str] | None:
    """The allowed values of a Literal or an enum (inside an Optional or a tuple too)."""
    for a in (ann, *typing.get_args(ann)):
        if typing.get_origin(a) is typing.Literal:
            return [str(v) for v in typing.get_args(a)]
        if isinstance(a, type) and issubclass(a, enum.Enum):
            return [str(m.value) for m in a]
        inner = typing.get_args(a)
        if typing.get_origin(a) is tuple and inner:
            return _choices(inner[0])
    return None


def _is_tuple(ann: Any) -> bool:
    return typing.get_origin(ann) is tuple or any(
        typing.get_origin(a) is tuple for a in typing.get_args(ann)
    )


def _show(v: Any) -> str:
    if isinstance(v, tuple | list):
        return " ".join(_show(x) for x in v)
    if isinstance(v, enum.Enum):
        return str(v.value)
    return "unset" if v is None else str(v)


def add_setting_flags(
    p: argparse.ArgumentParser | Any,
    cls: type[BaseSettings],
    *,
    only: Iterable[str] | None = None,
    skip: Iterable[str] = (),
    aliases: dict[str, list[str]] | None = None,
    append: Iterable[str] = (),
) -> None:
    """A ``--flag`` per field of ``cls`` (``only`` these, or all but ``skip``), each with its
    description, default, choices and environment variable in the help. Unset flags stay
    out of the parsed namespace, so the environment and the config file show through.
    Fields in ``append`` take one value per flag, repeated (``--generator-arg=--width=64``)."""
    names = list(only) if only is not None else list(cls.model_fields)
    for name in names:
        if name in skip:
            continue
        field = cls.model_fields[name]
        ann = field.annotation
        choices = _choices(ann)
        default = field.get_default(call_default_factory=True)
        bits = [field.description or ""]
        if choices:
            bits.append("one of " + ", ".join(choices))
        bits.append(f"default {_show(default)}; env {env_name(cls, name)}")
        helptext = "; ".join(b for b in bits if b)
        flags = [flag_name(name), *(aliases or {}).get(name, [])]
        kw: dict[str, Any] = {"dest": name, "default": argparse.SUPPRESS, "help": helptext}
        if name in append:
            p.add_argument(*flags, action="append", metavar="ARG", **kw)
        elif ann is bool or ann == bool | None:  # unset: stays out, --no-X sets False
            p.add_argument(*flags, action=argparse.BooleanOptionalAction, **kw)
        elif _is_tuple(ann):
            p.add_argument(*flags, nargs="+", metavar=name.upper(), **kw)
        else:
            p.add_argument(*flags, metavar=name.upper(), **kw)


def flags_of(ns: argparse.Namespace, cls: type[BaseSettings]) -> dict[str, Any]:
    """The settings given as flags in a parsed namespace."""
    return {k: v for k, v in vars(ns).items() if k in cls.model_fields}


def renamed(cls: type[BaseSettings]) -> dict[str, str]:
    """A settings class's older names: ``RENAMED`` (old field name -> today's), if it has one."""
    return dict(getattr(cls, "RENAMED", {}))


def _older_names(cls: type[BaseSettings], values: dict[str, Any], where: str) -> dict[str, Any]:
    """``values`` with each older name (``renamed(cls)``) under today's, logged; a value given
    under both names is refused (which one is meant?)."""
    out = dict(values)
    for old, new in renamed(cls).items():
        if old not in out:
            continue
        if new in out:
            raise SettingsError(
                f"{where}: both {old!r} and {new!r} are set; {old!r} is the older name of "
                f"{new!r}: keep one"
            )
        out[new] = out.pop(old)
        log.warning("%s: %r is now %r (the older name still works)", where, old, new)
    return out


def _older_env(cls: type[BaseSettings]) -> dict[str, Any]:
    """The environment's values under an older name (``HINTED_TRAINER_MODEL``), by today's."""
    values = {}
    for old, new in renamed(cls).items():
        value = os.environ.get(env_name(cls, old))
        if not value:
            continue
        if os.environ.get(env_name(cls, new)):
            raise SettingsError(
                f"both {env_name(cls, old)} and {env_name(cls, new)} are set; the first is the "
                "older name of the second: keep one"
            )
        log.warning(
            "%s is now %s (the older name still works)", env_name(cls, old), env_name(cls, new)
        )
        values[new] = value
    return values


def load(cls: type[S], config_file: Path | None = None, **flags: Any) -> S:
    """``cls`` from its defaults, then ``config_file`` (YAML or JSON), then its environment
    variables, then ``flags``; a setting's older name (``RENAMED``) is read in each layer.
    A bad value raises ``SettingsError`` naming the setting."""
    if config_file is not None and not Path(config_file).is_file():
        raise SettingsError(f"--config {config_file}: no such file; give a YAML or JSON file")
    flags = _older_names(cls, flags, "flags")
    older_env = _older_env(cls)

    def sources(
        _cls: type[BaseSettings],
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        layers = [init_settings, env_settings]
        if older_env:
            layers.append(InitSettingsSource(settings_cls, init_kwargs=older_env))
        if config_file is not None:
            layers.append(OlderNames(settings_cls, config_file))
        return tuple(layers)

    # the same name as the class, so that nothing internal shows in an error
    layered = type(cls.__name__, (cls,), {"settings_customise_sources": classmethod(sources)})
    try:
        return typing.cast(S, layered(**flags))
    except ValidationError as e:
        raise SettingsError(one_line(e, cls, flags, config_file)) from None
    except ValueError as e:  # a file that is not YAML, an environment value that is not JSON
        raise SettingsError(f"{cls.__name__}: {e}".splitlines()[0]) from None


def one_line(
    e: ValidationError,
    cls: type[BaseSettings],
    flags: dict[str, Any] | None = None,
    config_file: Path | None = None,
) -> str:
    """The first error of ``e`` as one line: the setting's flag, where its value came from
    (flag, variable or file), the value and what is wrong with it."""
    err = e.errors()[0]
    loc = err.get("loc", ())
    name = str(loc[0]) if loc else ""
    if name not in cls.model_fields:
        return f"{err.get('msg')} ({', '.join(map(str, loc)) or 'settings'})"
    if flags and name in flags:
        where = flag_name(name)
    elif config_file is not None and name not in _env_fields(cls):
        where = f"{flag_name(name)} (from {config_file})"
    else:
        where = f"{flag_name(name)} (env {_env_of(cls, name)})"
    more = f"; {len(e.errors()) - 1} more" if len(e.errors()) > 1 else ""
    value = err.get("input")
    msg = str(err.get("msg"))
    shown = "" if isinstance(value, dict) or "got " in msg else f", got {value!r}"
    return f"{where}: {msg}{shown}{more}"


def _env_of(cls: type[BaseSettings], name: str) -> str:
    """The variable that set ``name``: its own, or one of an older name."""
    older = [env_name(cls, old) for old, new in renamed(cls).items() if new == name]
    return next((v for v in older if os.environ.get(v)), env_name(cls, name))


def _env_fields(cls: type[BaseSettings]) -> set[str]:
    return {n for n in cls.model_fields if os.environ.get(_env_of(cls, n))}

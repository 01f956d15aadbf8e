"""Configuration from a TOML file and ``--set section.field=value`` overrides.

A command's configuration is a set of named *sections*, each a frozen config dataclass:
``localization`` (:class:`~planetcal.tasks.localization.config.LocalizationConfig`),
``gates`` (:class:`~planetcal.tasks.localization.gates.GateConfig`), ``reconstruction``
(:class:`~planetcal.tasks.sfm.config.ReconstructionConfig`, with its nested configs:
``reconstruction.features.name``), ``ground_plane`` (another name for
``reconstruction.ground``), ``selection``
(:class:`~planetcal.tasks.imagery.providers.selection.SelectionConfig`) and the command's
own options (``run``, ``calibrate`` or ``reconstruct``).

Precedence, lowest first: the dataclasses' defaults (or the reconstruction preset), the
``--config`` file, the command's own options given on the command line, ``--set``. Every
value is checked against its field's type (an int, a float, a Literal's allowed values,
a tuple of them, None for an optional field) and the new config is built with
:func:`dataclasses.replace`, so that its ``__post_init__`` checks run too. Any problem is
a :class:`ConfigError` with a one-line message naming the key, the value and what is
allowed.

Values are TOML values (``1``, ``0.5``, ``true``, ``"sift"``, ``[1.0, 0.5]``); a value
that does not parse as TOML is taken as a bare string (``sift``). TOML has no null: the
string ``none`` sets an optional field to None. :func:`dumps_toml` writes the resolved
sections back in the same form, so a written ``config.toml`` can be given to
``--config`` again.

This module imports no stage: the sections' classes are imported by the functions that
need them.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import types
import typing
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

from planetcal.tasks.config import config_hash

NONE_WORDS = ("none", "null")
GROUND_PLANE_ALIAS = ("ground_plane", ("reconstruction", "ground"))
"""``ground_plane.x`` is ``reconstruction.ground.x``: the road plane's config lives in the
reconstruction config, where the site model is built."""

CALIBRATION_SECTIONS = ("localization", "gates", "reconstruction", "selection")


class ConfigError(ValueError):
    """A config file or override that cannot be used; the message is one line."""


# -- the commands' own options -------------------------------------------------------------


@dataclass(frozen=True)
class RunOptions:
    """``planetcal run``, ``serve`` and ``demo``: which cameras, retries, time limits.

    Ages in days, waits in hours or seconds, distances in metres. ``providers``: the
    default imagery providers of cameras that name none (empty: the site job's own,
    mapillary and panoramax)."""

    all_cameras: bool = False
    max_age_days: float = 90.0
    retry_after_hours: float = 24.0
    max_gap_m: float = 60.0
    site_retries: int = 1
    retry_delay_s: float = 5.0
    reconstruct_timeout_s: float = 3600.0
    localize_timeout_s: float = 600.0
    site_timeout_s: float = 7200.0  # one site's whole wall-clock limit, children included
    offline: bool = False
    resume: bool = True
    providers: tuple[str, ...] = ()


@dataclass(frozen=True)
class CalibrateOptions:
    """``planetcal calibrate``: the imagery search radius (metres) and time limits (s)."""

    search_radius_m: float = 40.0
    reconstruct_timeout_s: float = 3600.0
    localize_timeout_s: float = 600.0
    offline: bool = False


@dataclass(frozen=True)
class ReconstructOptions:
    """``planetcal reconstruct``: the search radius around ``--lat/--lon`` (metres), the
    panoramic rig constraint and the reconstruction's time limit (seconds)."""

    radius_m: float = 40.0
    use_rig: bool = True
    reconstruct_timeout_s: float = 3600.0


# -- parsing -----------------------------------------------------------------------------


def parse_value(text: str) -> Any:
    """A ``--set`` value: a TOML value (``1``, ``2.5``, ``true``, ``"x"``, ``[1, 2]``,
    ``{name = "sift"}``), else the text itself as a string (``sift``)."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text.strip()


def parse_set(item: str) -> tuple[str, Any]:
    """``"section.field=value"`` -> (``"section.field"``, parsed value)."""
    key, sep, raw = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"--set {item!r}: expected section.field=value")
    if "." not in key:
        raise ConfigError(f"--set {item!r}: the key needs a section, e.g. localization.{key}")
    return key, parse_value(raw)


def load_config_file(path: str | Path) -> dict[str, Any]:
    """The tables of a TOML config file (a ``.json`` file is read as JSON)."""
    p = Path(path).expanduser()
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"cannot read config file {p}: {e.strerror or e}") from e
    try:
        doc = json.loads(text) if p.suffix.lower() == ".json" else tomllib.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"config file {p} is not valid {_kind(p)}: {e}") from e
    if not isinstance(doc, dict):
        raise ConfigError(f"config file {p} must hold tables of section.field values")
    return doc


def _kind(p: Path) -> str:
    return "JSON" if p.suffix.lower() == ".json" else "TOML"


def flatten(doc: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """A nested document as (dotted key, value) pairs, in document order."""
    out: list[tuple[str, Any]] = []
    for k, v in doc.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out += flatten(v, key + ".")
        else:
            out.append((key, v))
    return out


# -- applying ----------------------------------------------------------------------------


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if tp is type(None):
        return "none"
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin in (types.UnionType, typing.Union):
        return " | ".join(_type_name(a) for a in get_args(tp))
    if origin is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"list of {_type_name(args[0])}"
        return "[" + ", ".join(_type_name(a) for a in args) + "]"
    return getattr(tp, "__name__", str(tp))


class _Bad(Exception):
    """A value that does not fit a type (internal: becomes a ConfigError with the key)."""


def _coerce(value: Any, tp: Any) -> Any:
    """``value`` as the type ``tp`` wants, or raise _Bad."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (types.UnionType, typing.Union):
        args = get_args(tp)
        if type(None) in args and (
            value is None or (isinstance(value, str) and value.lower() in NONE_WORDS)
        ):
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a)
            except _Bad:
                continue
        raise _Bad
    if origin is Literal:
        if any(value == a and type(value) is type(a) for a in get_args(tp)):
            return value
        raise _Bad
    if origin is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            items = list(value) if isinstance(value, list | tuple) else [value]
            return tuple(_coerce(v, args[0]) for v in items)
        if not isinstance(value, list | tuple) or len(value) != len(args):
            raise _Bad
        return tuple(_coerce(v, a) for v, a in zip(value, args, strict=True))
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        raise _Bad
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise _Bad
    if tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str) and value.lower() in ("inf", "+inf", "-inf", "nan"):
            return float(value)
        raise _Bad
    if tp is str:
        if isinstance(value, str):
            return value
        raise _Bad
    if isinstance(tp, type) and isinstance(value, tp):
        return value
    raise _Bad


def _known(cls: type) -> str:
    return ", ".join(f.name for f in dataclasses.fields(cls))


def _set_path(obj: Any, path: Sequence[str], value: Any, key: str, where: str) -> Any:
    """``obj`` (a dataclass, at dotted path ``where``) with the field at ``path`` set to
    ``value``; ``key`` is the key as the user wrote it, for messages."""
    cls = type(obj)
    name = path[0]
    if name not in {f.name for f in dataclasses.fields(cls)}:
        raise ConfigError(f"unknown config key {key!r}; known keys of {where}: {_known(cls)}")
    tp = _hints(cls)[name]
    current = getattr(obj, name)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if current is None:
            current = tp()
        if len(path) > 1:
            new = _set_path(current, path[1:], value, key, f"{where}.{name}")
        elif isinstance(value, Mapping):
            new = current
            for k, v in flatten(value):
                new = _set_path(new, k.split("."), v, f"{key}.{k}", f"{where}.{name}")
        else:
            raise ConfigError(
                f"bad value for {key}: {_show(value)} is not a table of {tp.__name__} "
                f"fields (e.g. {key}.{dataclasses.fields(tp)[0].name}=...)"
            )
    elif len(path) > 1:
        raise ConfigError(f"unknown config key {key!r}: {where}.{name} has no fields")
    else:
        try:
            new = _coerce(value, tp)
        except _Bad:
            raise ConfigError(
                f"bad value for {key}: {_show(value)} (expected {_type_name(tp)})"
            ) from None
    try:
        return dataclasses.replace(obj, **{name: new})
    except (ValueError, TypeError) as e:
        raise ConfigError(f"bad value for {key}: {_show(value)} ({e})") from e


def _show(value: Any) -> str:
    if isinstance(value, str):
        return repr(value)
    return json.dumps(_plain(value), default=str)


def apply_overrides(
    sections: Mapping[str, Any],
    overrides: Iterable[tuple[str, Any]],
    aliases: Mapping[str, tuple[str, ...]] | None = None,
) -> dict[str, Any]:
    """``sections`` (name -> dataclass instance) with each ``(section.field..., value)``
    applied in order. ``aliases`` maps another section name to a path (``ground_plane``
    -> ``reconstruction.ground``). Raises ConfigError for an unknown section or key and
    for a bad value."""
    aliases = dict(aliases or {})
    out = dict(sections)
    for key, value in overrides:
        path = key.split(".")
        if any(not p for p in path):
            raise ConfigError(f"bad config key {key!r}: expected section.field")
        if path[0] in aliases:
            path = [*aliases[path[0]], *path[1:]]
        section = path[0]
        if section not in out:
            known = ", ".join(sorted([*out, *aliases]))
            raise ConfigError(f"unknown config section {section!r} in {key!r}; known: {known}")
        if len(path) == 1:
            if not isinstance(value, Mapping):
                raise ConfigError(f"bad config key {key!r}: expected section.field")
            for k, v in flatten(value):
                out = apply_overrides(out, [(f"{key}.{k}", v)], aliases)
            continue
        out[section] = _set_path(out[section], path[1:], value, key, section)
    return out


@dataclass(frozen=True)
class Overrides:
    """What the user asked for: a config file's document and the ``--set`` pairs, in the
    order they apply. JSON-able (:meth:`to_doc`), so it can cross into a Prefect flow's
    parameters."""

    pairs: tuple[tuple[str, Any], ...] = ()

    @classmethod
    def from_cli(
        cls,
        config_file: str | Path | None,
        sets: Sequence[str] = (),
        options: Sequence[tuple[str, Any]] = (),
    ) -> Overrides:
        """The file's values, then ``options`` (the command's own flags given on the
        command line, as (key, value)), then ``--set``."""
        pairs: list[tuple[str, Any]] = []
        if config_file is not None:
            pairs += flatten(load_config_file(config_file))
        pairs += list(options)
        pairs += [parse_set(s) for s in sets]
        return cls(tuple(pairs))

    def to_doc(self) -> list[list[Any]]:
        """The pairs as JSON-able ``[[key, value], ...]`` (tuples as lists)."""
        return [[k, _plain(v)] for k, v in self.pairs]

    @classmethod
    def from_doc(cls, doc: Sequence[Sequence[Any]] | Mapping[str, Any] | None) -> Overrides:
        """The inverse of :meth:`to_doc`; a nested mapping (a parsed file) is accepted too."""
        if not doc:
            return cls()
        if isinstance(doc, Mapping):
            return cls(tuple(flatten(doc)))
        return cls(tuple((str(k), v) for k, v in doc))

    def for_sections(self, names: Iterable[str]) -> Overrides:
        """The pairs whose section is one of ``names`` (``ground_plane`` counts as
        ``reconstruction``)."""
        wanted = set(names)
        if "reconstruction" in wanted:
            wanted.add(GROUND_PLANE_ALIAS[0])
        return Overrides(tuple((k, v) for k, v in self.pairs if k.split(".")[0] in wanted))


# -- the calibration sections ---------------------------------------------------------------


def calibration_sections(preset: str | None = None) -> dict[str, Any]:
    """The default calibration sections; ``reconstruction`` from the named preset."""
    from planetcal.tasks.imagery.providers.selection import SelectionConfig
    from planetcal.tasks.localization.config import LocalizationConfig
    from planetcal.tasks.localization.gates import GateConfig
    from planetcal.tasks.sfm.config import PRESETS, ReconstructionConfig

    if preset is not None and preset not in PRESETS:
        raise ConfigError(f"unknown reconstruction preset {preset!r}; known: {', '.join(PRESETS)}")
    return {
        "localization": LocalizationConfig(),
        "gates": GateConfig(),
        "reconstruction": PRESETS[preset] if preset else ReconstructionConfig(),
        "selection": SelectionConfig(),
    }


def resolve(
    options: Any | None,
    overrides: Overrides,
    preset: str | None = None,
    options_name: str = "run",
) -> dict[str, Any]:
    """Every section of a command, with ``overrides`` applied: the calibration sections
    and, under ``options_name``, the command's ``options`` (a dataclass instance; None:
    the command has none)."""
    sections = calibration_sections(preset)
    if options is not None:
        sections = {options_name: options, **sections}
    alias = {GROUND_PLANE_ALIAS[0]: GROUND_PLANE_ALIAS[1]}
    return apply_overrides(sections, overrides.pairs, alias)


def calibrate_config(
    sections: Mapping[str, Any], preset: str | None = None, search_radius_m: float = 40.0
) -> Any:
    """The :class:`~planetcal.tasks.pipeline.calibrate.CalibrateConfig` of resolved
    sections, or None when it equals the defaults (what the site job resolves None to).

    ``reconstruction`` and ``selection`` stay None where they are the defaults, as
    without any override, so that a run without overrides hashes as before.
    """
    from planetcal.tasks.pipeline.calibrate import CalibrateConfig

    defaults = calibration_sections(None)
    recon = sections["reconstruction"]
    keep_recon = preset is not None or recon != defaults["reconstruction"]
    cal = CalibrateConfig(
        localization=sections["localization"],
        gates=sections["gates"],
        search_radius_m=search_radius_m,
        reconstruction=recon if keep_recon else None,
        selection=sections["selection"] if sections["selection"] != defaults["selection"] else None,
    )
    return None if cal == CalibrateConfig(search_radius_m=search_radius_m) else cal


# -- writing -----------------------------------------------------------------------------


def _plain(value: Any) -> Any:
    """Tuples as lists, dataclasses as dicts: JSON and TOML values."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    return value


def section_doc(sections: Mapping[str, Any]) -> dict[str, Any]:
    """The sections as a nested document of plain values, fields in declaration order."""
    return {name: _plain(obj) for name, obj in sections.items()}


def _toml_value(v: Any) -> str:
    if v is None:
        return '"none"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    return json.dumps(str(v))


def _toml_key(k: str) -> str:
    bare = k.replace("_", "").replace("-", "").isalnum() and k.isascii()
    return k if bare else json.dumps(k)


def _toml_table(name: str, doc: Mapping[str, Any], lines: list[str]) -> None:
    scalars = [(k, v) for k, v in doc.items() if not isinstance(v, Mapping)]
    tables = [(k, v) for k, v in doc.items() if isinstance(v, Mapping)]
    if name:
        lines += ["", f"[{name}]"]
    lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in scalars]
    for k, v in tables:
        _toml_table(f"{name}.{_toml_key(k)}" if name else _toml_key(k), v, lines)


def dumps_toml(doc: Mapping[str, Any], header: Sequence[str] = ()) -> str:
    """``doc`` (nested tables of plain values) as TOML; ``header`` lines become comments.
    None is written as ``"none"``, which :func:`parse_value` and the optional fields read
    back as None."""
    lines = [f"# {h}" for h in header]
    _toml_table("", doc, lines)
    return "\n".join(lines).lstrip("\n") + "\n"


def write_resolved(path: Path, sections: Mapping[str, Any], header: Sequence[str] = ()) -> Path:
    """Write every section to ``path`` (``.toml``; ``.json`` by suffix) atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = section_doc(sections)
    text = (
        json.dumps(doc, indent=2) + "\n"
        if path.suffix.lower() == ".json"
        else dumps_toml(doc, header)
    )
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
    return path


def resolved_header(sections: Mapping[str, Any], calibrate: Any) -> list[str]:
    """Comment lines for a written config: what it is and the hashes that label the
    records made with it."""
    from planetcal.tasks import __version__

    lines = [
        f"planetcal {__version__}: the resolved configuration (defaults, preset, --config, "
        "options and --set applied).",
        "Give it back with --config to run again with the same settings.",
    ]
    if calibrate is not None:
        lines.append(f"calibration config hash: {config_hash(calibrate)}")
    lines.append(f"reconstruction config hash: {config_hash(sections['reconstruction'])}")
    return lines

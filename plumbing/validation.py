"""Config-file validation shared by both sides: one clear message naming the field, never a traceback."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping

import yaml


class ConfigError(ValueError):
    """A config file or block that is malformed: the message names the file, field and problem."""


class _UniqueKeyLoader(yaml.SafeLoader):
    """YAML's safe loader, refusing a key given twice in one mapping (PyYAML keeps the last one
    silently: a second ``safety:`` block would replace the first)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: dict[Any, int] = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if isinstance(key, (str, int, float, bool)) or key is None:
                if key in seen:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"duplicate key {key!r} (first on line {seen[key] + 1})", key_node.start_mark)
                seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG,
                                 _UniqueKeyLoader.construct_mapping)  # type: ignore[arg-type]


def parse_yaml(text: str) -> Any:
    """YAML text with every mapping's keys unique (yaml.YAMLError otherwise)."""
    return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 (a SafeLoader)


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping; a missing file or bad YAML becomes a ``ConfigError``."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read config: {exc.strerror or exc}") from None
    try:
        data = parse_yaml(text)
    except yaml.MarkedYAMLError as exc:  # one line: where, and what
        mark = exc.problem_mark
        where = f" line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise ConfigError(f"{p}:{where}: not valid YAML: {exc.problem or exc.context}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: top level must be a mapping, got {type(data).__name__}")
    return data


def check_keys(block: Mapping[str, Any], allowed: set[str] | frozenset[str], where: str,
               required: set[str] | frozenset[str] = frozenset()) -> None:
    """Reject unknown keys (typos) and missing required ones, naming them and the alternatives."""
    if not isinstance(block, Mapping):
        raise ConfigError(f"{where}: expected a mapping, got {type(block).__name__}")
    unknown = sorted(set(block) - set(allowed))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")
    missing = sorted(set(required) - set(block))
    if missing:
        raise ConfigError(f"{where}: missing key(s) {missing}")


def _finite(v: Any, name: str) -> float:
    """A real, finite number (NaN and infinity compare false with every limit: they would disable it)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{name}: expected a number, got {v!r}")
    try:
        f = float(v)
    except OverflowError:  # an int past float range
        raise ConfigError(f"{name}: expected a finite number, got {v!r}") from None
    if not math.isfinite(f):
        raise ConfigError(f"{name}: expected a finite number, got {v!r}")
    return f


def get_number(block: Mapping[str, Any], key: str, where: str, default: float | None = None, *,
               minimum: float | None = None, maximum: float | None = None, positive: bool = False,
               integer: bool = False) -> float:
    """A real, finite number from a block, range-checked (and whole, with ``integer``), with the field
    named in any error."""
    if key not in block:
        if default is None:
            raise ConfigError(f"{where}.{key}: missing")
        return default
    v = _finite(block[key], f"{where}.{key}")
    if integer and not v.is_integer():
        raise ConfigError(f"{where}.{key}: expected a whole number, got {v:g}")
    if positive and not v > 0:
        raise ConfigError(f"{where}.{key}: must be > 0, got {v:g}")
    if minimum is not None and v < minimum:
        raise ConfigError(f"{where}.{key}: must be >= {minimum:g}, got {v:g}")
    if maximum is not None and v > maximum:
        raise ConfigError(f"{where}.{key}: must be <= {maximum:g}, got {v:g}")
    return v


def get_vector(block: Mapping[str, Any], key: str, where: str, length: int, default: list[float] | None = None,
               *, positive: bool = False, nonnegative: bool = False) -> list[float]:
    """A list of ``length`` numbers, with the field and the offending index named in any error."""
    if key not in block:
        if default is None:
            raise ConfigError(f"{where}.{key}: missing")
        return list(default)
    v = block[key]
    if not isinstance(v, (list, tuple)) or len(v) != length:
        raise ConfigError(f"{where}.{key}: expected a list of {length} numbers, got {v!r}")
    out = []
    for i, x in enumerate(v):
        x = _finite(x, f"{where}.{key}[{i}]")
        if positive and not x > 0:
            raise ConfigError(f"{where}.{key}[{i}]: must be > 0, got {x}")
        if nonnegative and x < 0:
            raise ConfigError(f"{where}.{key}[{i}]: must be >= 0, got {x}")
        out.append(float(x))
    return out


def get_int(block: Mapping[str, Any], key: str, where: str, default: int | None = None, *,
            minimum: float | None = None, maximum: float | None = None) -> int:
    """A whole number (1.5 cycles is a typo, not 1), range-checked, the field named in any error."""
    return int(get_number(block, key, where, None if default is None else float(default), minimum=minimum,
                          maximum=maximum, integer=True))


def get_bool(block: Mapping[str, Any], key: str, where: str, default: bool) -> bool:
    """A YAML boolean: ``"no"``, ``0`` or ``"false"`` are refused, not read as truthy or falsy."""
    v = block.get(key, default)
    if not isinstance(v, bool):
        raise ConfigError(f"{where}.{key}: expected true or false, got {v!r}")
    return v


def get_str(block: Mapping[str, Any], key: str, where: str, default: str) -> str:
    v = block.get(key, default)
    if not isinstance(v, str) or not v:
        raise ConfigError(f"{where}.{key}: expected a non-empty string, got {v!r}")
    return v


def get_block(block: Mapping[str, Any], key: str, where: str) -> dict[str, Any]:
    """A nested mapping (absent or null: empty); anything else is refused naming the key."""
    v = block.get(key)
    if v is None:
        return {}
    if not isinstance(v, Mapping):
        raise ConfigError(f"{where}.{key}: expected a mapping of keys, got {v!r}")
    return dict(v)


def as_block(block: Any, where: str) -> dict[str, Any]:
    """``block`` itself as a mapping (None: empty), refused naming ``where`` otherwise."""
    if block is None:
        return {}
    if not isinstance(block, Mapping):
        raise ConfigError(f"{where}: expected a mapping of keys, got {block!r}")
    return dict(block)


def get_path(block: Mapping[str, Any], key: str, where: str, base: Path) -> Path:
    """A file named relative to the config's folder, which must exist."""
    v = block.get(key)
    if not isinstance(v, str) or not v:
        raise ConfigError(f"{where}.{key}: expected a file path, got {v!r}")
    p = (base / v).resolve()
    if not p.is_file():
        raise ConfigError(f"{where}.{key}: no such file {p}")
    return p

"""Reading a YAML config file into a validated model; an error names the file and the dotted field."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import yaml
from pydantic import ValidationError

from .graphloc import GraphlocConfig

__all__ = ["ConfigError", "load_config", "read_yaml_mapping", "validate_section"]


class ConfigError(ValueError):
    pass


def load_config(path: Optional[str | Path] = None) -> GraphlocConfig:
    """Defaults when ``path`` is None; otherwise the YAML merged over them, validated."""
    if path is None:
        return GraphlocConfig()
    p = Path(path)
    return validate_section(GraphlocConfig, read_yaml_mapping(p), p)


class _UniqueKeyLoader(yaml.SafeLoader):
    """YAML's safe loader, but a key given twice in one mapping is an error (YAML itself lets the last win)."""


def _unique_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    seen: dict = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"key {key!r} given twice (first at line {seen[key] + 1})", key_node.start_mark)
        seen[key] = key_node.start_mark.line
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _unique_mapping)


def read_yaml_mapping(p: Path) -> dict:
    """The top-level mapping of a YAML config file, or a ConfigError naming the file."""
    if p.is_dir():
        raise ConfigError(f"{p}: is a folder, not a config file")
    try:
        data = yaml.load(p.read_text(), Loader=_UniqueKeyLoader) or {}
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: not valid YAML ({exc})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: top level must be a mapping of sections")
    return data


def validate_section(model, data: dict, p: Path, prefix: str = ""):
    """``model`` validated from ``data``; the first error names the file and the dotted field."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = prefix + ".".join(str(x) for x in first["loc"])
        raise ConfigError(f"{p}: {where}: {first['msg']} ({exc.error_count()} error(s))") from None

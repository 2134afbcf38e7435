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


def read_yaml_mapping(p: Path) -> dict:
    """The top-level mapping of a YAML config file, or a ConfigError naming the file."""
    try:
        data = yaml.safe_load(p.read_text()) or {}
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

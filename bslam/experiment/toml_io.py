"""TOML text for experiment and study files: reading one (errors name the file) and writing a nested dict back
(the run folder's resolved ``config.toml``). Imports nothing of bslam but the errors."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

from bslam.errors import ConfigError

__all__ = ["read_toml", "to_toml"]


def read_toml(path, what: str = "experiment") -> dict:
    """The tables of a TOML file; a missing, unreadable or malformed file is a :class:`ConfigError` naming it."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: {what} file not found") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read ({e.strerror})") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not a UTF-8 text file (byte {e.start}: {e.object[e.start:e.start + 1]!r}); "
                          f"a TOML {what} file is UTF-8 text") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None


# ----------------------------------------------------------------------------- TOML writer

def _toml_key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else _toml_str(k)


def _toml_str(s: str) -> str:
    out = s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n").replace("\t", "\\t")
    return f'"{out}"'


def _toml_value(v) -> str:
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
        return _toml_str(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    if v is None:
        raise ConfigError("TOML has no null value; leave the key out instead")
    raise ConfigError(f"cannot write {type(v).__name__} to TOML")


def to_toml(d: dict, header: str = "") -> str:
    """Write a nested dict as TOML (top-level scalars, then one table per nested dict)."""
    lines = [f"# {ln}" for ln in header.splitlines()] if header else []
    scal = {k: v for k, v in d.items() if not isinstance(v, dict)}
    tabs = {k: v for k, v in d.items() if isinstance(v, dict)}
    for k, v in scal.items():
        if isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            continue
        lines.append(f"{_toml_key(k)} = {_toml_value(v)}")

    def table(name, t):
        lines.append("")
        lines.append(f"[{name}]")
        sub = {}
        arrays = {}
        for k, v in t.items():
            if isinstance(v, dict) and v and any(isinstance(x, dict) for x in v.values()):
                sub[k] = v
            elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
                arrays[k] = v
            else:
                lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in sub.items():
            table(f"{name}.{_toml_key(k)}", v)
        for k, arr in arrays.items():
            for item in arr:
                lines.append("")
                lines.append(f"[[{name}.{_toml_key(k)}]]")
                for kk, vv in item.items():
                    lines.append(f"{_toml_key(kk)} = {_toml_value(vv)}")

    for k, v in tabs.items():
        table(_toml_key(k), v)
    return "\n".join(lines) + "\n"

"""The stack's YAML configuration files, shipped as package data.

Every tunable number lives in a file under this folder; code loads it through
``planners.config`` into typed, frozen dataclasses.
"""

from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parent


def resolve(kind: str, name_or_path: str | Path) -> Path:
    """Path of a config: ``name_or_path`` is a file path, or a name looked up as ``configs/<kind>/<name>.yaml``.

    A value that names an existing file (or contains a path separator, or ends in ``.yaml``/``.yml``) is
    taken as a path; otherwise it is a shipped name. Raises ``FileNotFoundError`` listing what exists.
    """
    text = str(name_or_path)
    candidate = Path(text).expanduser()
    looks_like_path = candidate.suffix in (".yaml", ".yml") or "/" in text or "\\" in text
    if candidate.is_file():
        return candidate.resolve()
    if looks_like_path:
        raise FileNotFoundError(f"{kind} file not found: {text}")
    shipped = CONFIG_DIR / kind / f"{text}.yaml"
    if shipped.is_file():
        return shipped
    names = ", ".join(available(kind)) or "none"
    raise FileNotFoundError(f"no {kind} named {text!r} (shipped: {names}; or give a path to a .yaml file)")


def available(kind: str) -> list[str]:
    """Names of the shipped configs of one kind, e.g. ``available("tracks")``."""
    return sorted(p.stem for p in (CONFIG_DIR / kind).glob("*.yaml"))

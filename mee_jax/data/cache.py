"""Where generated data lives: ``$MEE_JAX_CACHE`` if set, else ``~/.cache/mee_jax``; and how its small JSON
files are written."""

from __future__ import annotations

import json
import os
import pathlib
from typing import Any


def cache_dir() -> pathlib.Path:
    """The root directory for generated datasets (not created here; writers create what they need)."""
    override = os.environ.get("MEE_JAX_CACHE")
    if override:
        return pathlib.Path(override).expanduser()
    return pathlib.Path.home() / ".cache" / "mee_jax"


def write_json_atomically(path: str | pathlib.Path, value: Any) -> None:
    """Writes ``value`` as JSON through a temporary file renamed over ``path``, so a killed writer leaves no
    partial file."""
    path = pathlib.Path(path)
    temporary = path.with_name(f".{path.name}.tmp")
    temporary.write_text(json.dumps(value, indent=1) + "\n")
    os.replace(temporary, path)

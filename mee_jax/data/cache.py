"""Where generated data lives: ``$MEE_JAX_CACHE`` if set, else ``~/.cache/mee_jax``."""

from __future__ import annotations

import os
import pathlib


def cache_dir() -> pathlib.Path:
    """The root directory for generated datasets (not created here; writers create what they need)."""
    override = os.environ.get("MEE_JAX_CACHE")
    if override:
        return pathlib.Path(override).expanduser()
    return pathlib.Path.home() / ".cache" / "mee_jax"

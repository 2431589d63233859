"""Where the project's outside data lives: recorded crowds, datasets, models.

The data is not part of the repository (it is large and has licences of its own): it
sits in ``shared/data`` beside the checkout, as the team's machines have it, or
wherever ``OMMATIDIA_DATA`` points.  Site files name such files as
``data:relative/path`` (see :func:`resolve_data_path`), so a built-in sequence can
replay a recorded crowd without copying it into the package.
"""

from __future__ import annotations

import os
from pathlib import Path

#: How a site file names a file under the data folder.
DATA_PREFIX = "data:"
DATA_ENV = "OMMATIDIA_DATA"


def data_root() -> Path | None:
    """The data folder, or None where this machine has none: ``OMMATIDIA_DATA``, else
    ``shared/data`` beside the checkout or beside any folder above it (a worktree or a
    clone one level further down still finds it)."""
    if DATA_ENV in os.environ:
        root = Path(os.environ[DATA_ENV])
        return root if root.is_dir() else None
    checkout = Path(__file__).resolve().parents[1]
    return next((above / "shared" / "data" for above in checkout.parents
                 if (above / "shared" / "data").is_dir()), None)


def where_data_is_looked_for() -> str:
    """The places :func:`data_root` looks, for messages."""
    if DATA_ENV in os.environ:
        return f"{DATA_ENV}={os.environ[DATA_ENV]}, not a folder"
    return f"shared/data beside the checkout or any folder above it; set {DATA_ENV}"


def resolve_data_path(name: str) -> Path:
    """The file a ``data:relative/path`` name means; ValueError saying where it was looked
    for when the data folder is missing (the caller names the key)."""
    relative = name[len(DATA_PREFIX):].lstrip("/")
    root = data_root()
    if root is None:
        raise ValueError(f"'{name}' names the shared data folder, which is not on this "
                         f"machine (looked for {where_data_is_looked_for()})")
    return root / relative

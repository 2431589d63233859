"""Where the project's outside data lives (``../shared/data`` beside the checkout, as
the team's machines have it; ``OMMATIDIA_DATA`` overrides), and skips for tests whose
data is not on this machine (a clone in a temporary folder: point ``OMMATIDIA_DATA`` at
the data to run them there)."""

import os
from pathlib import Path

import pytest


def data_root() -> Path | None:
    """The shared data folder, or None where this machine has none: ``OMMATIDIA_DATA``,
    else ``shared/data`` beside the checkout or beside any folder above it (a worktree or
    a clone one level further down still finds it)."""
    if "OMMATIDIA_DATA" in os.environ:
        root = Path(os.environ["OMMATIDIA_DATA"])
        return root if root.is_dir() else None
    checkout = Path(__file__).resolve().parents[1]
    return next((above / "shared" / "data" for above in checkout.parents
                 if (above / "shared" / "data").is_dir()), None)


def shared(relative: str) -> Path:
    """The path of ``relative`` under the shared data; the test is skipped, saying what
    is missing, where this machine does not have it."""
    root = data_root()
    path = (root or Path("../shared/data")) / relative
    if root is None or not path.exists():
        pytest.skip(f"shared data {path} is not on this machine")
    return path

"""Helpers for tests of site-file tables: a street variant on disk, and the check that a
bad value is reported with the file, the key and the reason."""

from __future__ import annotations

from pathlib import Path

import pytest

from sim_bridge.site import SiteError, load_site


def street_variant(tmp_path: Path, text: str, name: str = "variant.toml") -> Path:
    """A site file that takes the street and adds ``text`` (TOML tables)."""
    path = tmp_path / name
    path.write_text('base = "street"\n' + text)
    return path


def assert_site_error(path: Path, key: str, reason: str) -> None:
    """Loading ``path`` fails with one message naming the file, the key and the reason."""
    with pytest.raises(SiteError) as info:
        load_site(path)
    message = str(info.value)
    assert message.startswith(f"{path}: {key}: ")
    assert reason in message

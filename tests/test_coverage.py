"""The built-in camera layouts leave no blind strip (>= 98 % of the walkable area seen)."""

import pytest

from shared_data import builtin_site
from sim_bridge.site import builtin_sites, coverage, load_site


@pytest.mark.parametrize("name", ["street", "font", "plaza"] + builtin_sites())
def test_builtin_scenes_are_covered(name):
    result = coverage(builtin_site(name))
    assert result["at_least_1"] >= 0.98
    assert result["at_least_2"] >= 0.4  # the views overlap substantially
    assert result["samples"] > 1000


def test_the_plaza_is_seen_from_three_sides_everywhere():
    """Every point of the plaza is in at least three cameras' views, so that the
    network must fuse, not merely hand over (see plaza.toml)."""
    from sim_bridge.site import camera_sees, walkable_samples
    site = load_site("plaza")
    points = walkable_samples(site)
    seen = sum(camera_sees(c, points, site.sensor) for c in site.camera_models().values())
    assert seen.min() >= 3 and (seen == 6).mean() > 0.5


def test_single_camera_site_fails():
    street = load_site("street")
    lonely = street.model_copy(update={"cameras": street.cameras[:1], "graph": []})
    assert coverage(lonely)["at_least_1"] < 0.98
    assert coverage(lonely)["at_least_2"] == 0.0

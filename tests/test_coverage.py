"""The built-in camera layouts leave no blind strip (>= 98 % of the walkable area seen)."""

import pytest

from sim_bridge.site import builtin_sites, coverage, load_site


@pytest.mark.parametrize("name", ["street", "font"] + builtin_sites())
def test_builtin_scenes_are_covered(name):
    result = coverage(load_site(name))
    assert result["at_least_1"] >= 0.98
    assert result["at_least_2"] >= 0.4  # the views overlap substantially
    assert result["samples"] > 1000


def test_single_camera_site_fails():
    street = load_site("street")
    lonely = street.model_copy(update={"cameras": street.cameras[:1], "graph": []})
    assert coverage(lonely)["at_least_1"] < 0.98
    assert coverage(lonely)["at_least_2"] == 0.0

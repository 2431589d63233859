"""shared_data.py: missing outside data fails a CI run, naming the path looked for and
OMMATIDIA_DATA, and is a skip elsewhere."""

import pytest

from shared_data import shared, under_ci


def test_missing_data_under_ci_fails_naming_the_path_and_the_remedy(monkeypatch, tmp_path):
    monkeypatch.setenv("CI", "true")
    monkeypatch.setenv("OMMATIDIA_DATA", str(tmp_path / "nowhere"))
    with pytest.raises(pytest.fail.Exception) as failed:
        shared("multiviewx-sample")
    said = str(failed.value)
    assert f"OMMATIDIA_DATA={tmp_path / 'nowhere'}, not a folder" in said
    assert "multiviewx-sample" in said and "set OMMATIDIA_DATA=" in said and "CI" in said


def test_a_missing_file_in_a_data_folder_under_ci_fails_naming_it(monkeypatch, tmp_path):
    monkeypatch.setenv("CI", "true")
    monkeypatch.setenv("OMMATIDIA_DATA", str(tmp_path))
    with pytest.raises(pytest.fail.Exception, match="OMMATIDIA_DATA") as failed:
        shared("pets2009-s2l1/vtest.avi")
    assert str(tmp_path / "pets2009-s2l1" / "vtest.avi") in str(failed.value)


def test_missing_data_outside_ci_is_a_skip_saying_what_is_missing(monkeypatch, tmp_path):
    monkeypatch.delenv("CI", raising=False)
    monkeypatch.setenv("OMMATIDIA_DATA", str(tmp_path / "nowhere"))
    with pytest.raises(pytest.skip.Exception, match="multiviewx-sample"):
        shared("multiviewx-sample")
    monkeypatch.setenv("CI", "false")
    with pytest.raises(pytest.skip.Exception, match="OMMATIDIA_DATA"):
        shared("multiviewx-sample")


def test_data_that_is_there_is_its_path(monkeypatch, tmp_path):
    monkeypatch.setenv("CI", "true")
    monkeypatch.setenv("OMMATIDIA_DATA", str(tmp_path))
    (tmp_path / "obsmat.txt").write_text("1\n")
    assert shared("obsmat.txt") == tmp_path / "obsmat.txt"


@pytest.mark.parametrize("value, ci", [("true", True), ("1", True), ("yes", True),
                                       ("", False), ("0", False), ("false", False)])
def test_ci_is_any_value_but_empty_0_false_or_no(monkeypatch, value, ci):
    monkeypatch.setenv("CI", value)
    assert under_ci() is ci

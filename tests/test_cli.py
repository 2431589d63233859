"""The command line as a new user meets it: help, one-line errors, output folders, names."""

import pytest

from services.cli import main
from site_files import street_variant


def _fails(capsys, *argv: str) -> str:
    """``ommatidia ARGV`` fails with exit code 2 and prints one line on stderr."""
    with pytest.raises(SystemExit) as info:
        main(list(argv))
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    return err


def test_bare_ommatidia_prints_the_commands_and_runs_nothing(capsys):
    assert main([]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: ommatidia") and "run" in out and "frames" not in out


@pytest.mark.parametrize("argv, says", [
    (["run", "--frames", "-5"], "argument --frames: expected a positive integer, got -5"),
    (["run", "--seed", "abc"], "argument --seed: invalid int value: 'abc'"),
    (["run", "--mode", "solo"], "argument --mode: invalid choice: 'solo'"),
    (["run", "--delay-ms", "-3", "--realtime"], "argument --delay-ms: expected a number >= 0"),
])
def test_a_bad_flag_is_one_line_that_names_it(capsys, argv, says):
    err = _fails(capsys, *argv)
    assert err.startswith("ommatidia run: error: ") and says in err
    assert "(see `ommatidia run --help`)" in err


def test_help_says_the_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "(default: collaborative)" in out and "(default: 0)" in out


def test_an_output_folder_is_never_made_silently(tmp_path, capsys):
    plot = tmp_path / "no" / "such" / "x.png"
    assert main(["run", "street-sparse", "--frames", "1", "--quiet", "--plot", str(plot)]) == 2
    assert f"--plot {plot}: no folder {plot.parent}" in capsys.readouterr().err
    assert not (tmp_path / "no").exists()
    assert main(["run", "street-sparse", "--frames", "1", "--quiet", "--plot", "none",
                 "--json", str(tmp_path / "nope" / "m.json")]) == 2
    assert not (tmp_path / "nope").exists()


def test_an_empty_site_file_says_it_is_empty(tmp_path, capsys):
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    assert main(["run", str(empty), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"ommatidia: {empty}: the file is empty") and "\n" not in err


@pytest.mark.parametrize("body, says", [
    ("[pedestrians]\ncont = 5\n", "pedestrians.cont: not a key here; did you mean `count`?"),
    ("framerate_hz = 5\n", "framerate_hz: not a key here; did you mean `frame_rate_hz`?"),
    ("[tracker]\nmax_mises = 3\n", "unknown tracker setting 'max_mises'; did you mean "
                                   "`max_misses`?"),
    ("[sensor]\nzzz = 1\n", "sensor.zzz: not a key here; the keys are p_detect_full,"),
])
def test_an_unknown_key_names_the_nearest_valid_one(tmp_path, capsys, body, says):
    assert main(["run", str(street_variant(tmp_path, body)), "--quiet"]) == 2
    assert says in capsys.readouterr().err


def test_pictures_are_named_after_what_was_run(tmp_path, capsys):
    assert main(["run", "street-sparse", "--frames", "2", "--quiet", "--out", str(tmp_path),
                 "--realtime"]) == 0
    assert (tmp_path / "street-sparse_collaborative_seed0_realtime.png").exists()
    assert main(["run", "street-sparse", "--frames", "2", "--quiet", "--out", str(tmp_path),
                 "--drones", "1", "--policy", "hover"]) == 0
    out = capsys.readouterr().out
    assert (tmp_path / "street-sparse_collaborative_seed0_1drones_hover.png").exists()
    assert "drones: 1 flew, MPC median" in out
    assert "of the trackers classified (belief > 0.95)" in out

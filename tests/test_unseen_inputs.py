"""Inputs the shipped files never exercise: each test pins one defect found by feeding the tool
files of a user's own (other pipes, currents, gains, spreads, unreadable files), and fails on the
code before its fix.  Most of them stop at input checking (no closed loop is compiled)."""

import pathlib

import pytest

from jaxauv import cli


def _error(capsys, argv):
    code = cli.main(argv)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return code, err


# ------------------------------------------------------------ files that cannot be read as text

@pytest.mark.parametrize("kind", ["directory", "binary"])
def test_unreadable_files_are_one_line_errors_naming_that_file(tmp_path, capsys, kind):
    bad = tmp_path / "input"
    if kind == "directory":
        bad.mkdir()
        fragment = f"{bad}: is a directory, not a file"
    else:
        bad.write_bytes(b"\xff\xfe\x00binary")
        fragment = f"{bad}: not a UTF-8 text file"
    scenario = tmp_path / "s.toml"
    scenario.write_text("[setpoint]\nyaw_deg = 5.0\n")
    out = tmp_path / "out"
    for argv in (["evaluate", "--scenario", str(bad)],
                 ["evaluate", "--scenario", str(scenario), "--gains", str(bad)],
                 ["tune", "--scenario", str(bad), "--out", str(out / "g.json")],
                 ["identify", "--log", str(bad), "--out", str(out / "c.json")],
                 ["robustness", "--scenario", str(scenario), "--spread", str(bad), "--samples", "2",
                  "--out", str(out)]):
        code, err = _error(capsys, argv)
        # the message names the unreadable file, never the scenario beside it
        assert code == 2 and fragment in err, (argv, err)
    assert not out.exists()

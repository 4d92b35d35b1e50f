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


# ------------------------------------------------------------ gains at the edges of their range

def _gains_file(tmp_path, axis, key, value):
    import json

    from jaxauv import io

    table = io.recommended_gains().to_dict()
    table[axis][key] = value
    path = tmp_path / f"g_{axis}_{key}.json"
    path.write_text(json.dumps(table))
    return path


@pytest.mark.parametrize("value,fragment", [
    (20.0, "N*Ts"),  # N Ts = 2 exactly at the file's 0.1 s: the float32 period 0.099999994 let it through
    (1e-300, "pitch.N: 1e-300 underflows float32"),  # positive in the file, 0 in the run
])
def test_derivative_filter_at_its_limits_is_refused(tmp_path, capsys, value, fragment):
    scenario = tmp_path / "s.toml"
    scenario.write_text("[simulation]\nduration_s = 0.1\ndt_s = 0.01\ncontrol_period_s = 0.1\n")
    gains = _gains_file(tmp_path, "pitch", "N", value)
    code, err = _error(capsys, ["evaluate", "--scenario", str(scenario), "--gains", str(gains)])
    assert code == 2 and str(gains) in err and fragment in err
    # just inside the limit still runs: 19.9 * 0.1 = 1.99
    assert cli.main(["evaluate", "--json", "--scenario", str(scenario),
                     "--gains", str(_gains_file(tmp_path, "pitch", "N", 19.9))]) == 0

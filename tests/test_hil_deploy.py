"""jaxauv deploy: what is refused before anything is sent, and a firmware of another protocol version."""

import json
import os
import threading
import time
import tty

import pytest

pytest.importorskip("serial", reason="pyserial is not installed")

import hil_support as H  # noqa: E402
from jaxauv import io  # noqa: E402
from jaxauv.cli import main  # noqa: E402
from jaxauv.hil import messages as M, protocol as P  # noqa: E402
from jaxauv.hil.deploy import DeployError, deploy, validate  # noqa: E402
from jaxauv.hil.link import Link, open_port  # noqa: E402
from jaxauv.hil.models import gains_message  # noqa: E402

GOOD = json.loads(open(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                    "jaxauv", "data", "recommended_gains.json")).read())


def _gains_file(tmp_path, edit, name="g.json"):
    doc = json.loads(json.dumps(GOOD))
    edit(doc)
    path = tmp_path / name
    path.write_text(json.dumps(doc) if not isinstance(doc, str) else doc)
    return str(path)


# (edit, key the one-line error must name)
CORPUS = [
    (lambda d: d["pitch"].__setitem__("D", -1.0), "pitch.D"),
    (lambda d: d["yaw"].__setitem__("P", -0.5), "yaw.P"),
    (lambda d: d["sway"].__setitem__("I", -1e-3), "sway.I"),
    (lambda d: d["heave"].__setitem__("N", 25.0), "heave.N"),  # N Ts = 2.5
    (lambda d: d["surge"].__setitem__("N", 20.5), "surge.N"),  # N Ts = 2.05
    (lambda d: d["surge"].__setitem__("N", 0.0), "surge.N"),
    (lambda d: d.pop("yaw"), "yaw"),
    (lambda d: d.__setitem__("roll", {"P": 1, "I": 0, "D": 0, "N": 1}), "roll"),
    (lambda d: d["pitch"].__setitem__("Q", 1.0), "pitch.Q"),
    (lambda d: d["pitch"].__setitem__("P", "big"), "pitch.P"),
    (lambda d: d["pitch"].__setitem__("P", 1e39), "pitch.P"),  # not a float32
]


@pytest.mark.parametrize("edit,key", CORPUS)
def test_bad_gains_exit_2_naming_the_key_and_send_nothing(edit, key, tmp_path, capsys):
    path = _gains_file(tmp_path, edit)
    # the port does not exist: had anything been opened or sent the error would be about the port
    code = main(["deploy", path, "--port", str(tmp_path / "no-such-tty")])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and path in err and key in err, err


def test_non_finite_gain_literal(tmp_path, capsys):
    path = tmp_path / "nan.json"
    path.write_text(json.dumps(GOOD).replace('"P": 30.03', '"P": NaN'))
    assert main(["deploy", str(path), "--port", str(tmp_path / "no-such-tty")]) == 2
    assert str(path) in capsys.readouterr().err


def test_unsupported_controller_options(tmp_path, capsys):
    with open(os.path.join(os.path.dirname(io.__file__), "data", "table4_set1.toml")) as fh:
        text = fh.read()
    s = tmp_path / "smooth.toml"
    s.write_text(text.replace('logic = "hard"', 'logic = "smooth"'))
    _, scen = io.load_scenario(s)
    with pytest.raises(io.ConfigError, match=r"smooth.toml: \[controller\] logic"):
        validate(io.recommended_gains(), scen, "g.json", str(s))
    path = _gains_file(tmp_path, lambda d: None)
    assert main(["deploy", path, "--scenario", str(s), "--port", str(tmp_path / "nope")]) == 2
    assert f"{s}: [controller] logic" in capsys.readouterr().err


def test_command_filter_goes_with_the_gains(tmp_path):
    """The firmware has the command low-pass: a scenario's time constants pass validation and travel in
    GAINS_SET with the option bit; one that the link cannot carry is refused naming the file and key."""
    import equinox as eqx
    import numpy as np

    with open(os.path.join(os.path.dirname(io.__file__), "data", "table4_set1.toml")) as fh:
        text = fh.read().replace("command_filter_s", "# command_filter_s")  # whatever the built-in sets
    f = tmp_path / "filtered.toml"
    f.write_text(text.replace('logic = "hard"', 'logic = "hard"\ncommand_filter_s = [0.1, 0.25, 0.0, 0.15, 60.0]'))
    _, scen = io.load_scenario(f)
    validate(io.recommended_gains(), scen, "g.json", str(f))
    msg = gains_message(io.recommended_gains(), scen)
    bit = M.GAIN_OPTIONS["command_filter"]
    assert msg.options & bit and msg.command_tau_s == tuple(float(np.float32(x)) for x in (0.1, 0.25, 0.0, 0.15, 60.0))
    f0 = tmp_path / "plain.toml"
    f0.write_text(text)
    _, plain = io.load_scenario(f0)
    msg0 = gains_message(io.recommended_gains(), plain)
    assert not msg0.options & bit and msg0.command_tau_s == (0.0,) * 5
    assert P.gains_crc(msg) != P.gains_crc(msg0)
    # the loader and Scenario's own check refuse these already; a scenario edited in place reaches validate
    for bad in (np.nan, -0.1, 61.0, np.inf):
        tau = np.array([0.1, 0.2, 0.3, bad, 0.5], np.float32)
        with pytest.raises(io.ConfigError, match=r"filtered.toml: \[controller\] command_filter_s: pitch"):
            validate(io.recommended_gains(), eqx.tree_at(lambda x: x.command_filter, scen, tau), "g.json", str(f))


def test_good_gains_pass_validation_and_the_port_is_next(tmp_path, capsys):
    path = _gains_file(tmp_path, lambda d: None)
    code = main(["deploy", path, "--port", str(tmp_path / "no-such-tty")])
    err = capsys.readouterr().err
    assert code == 2 and "--port" in err and "cannot open" in err


def test_refuses_1200_baud(tmp_path, capsys):
    path = _gains_file(tmp_path, lambda d: None)
    assert main(["deploy", path, "--port", "loop://", "--baud", "1200"]) == 2
    assert "1200" in capsys.readouterr().err


class _ForeignDue:
    """A peer on a pty that speaks another protocol version: it sends STATUS frames nobody here can accept."""

    def __init__(self, version=M.PROTOCOL_VERSION + 1):
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        os.close(slave)
        self.version = version
        self.stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        end = time.monotonic() + 20
        while not self.stop and time.monotonic() < end:
            try:
                os.write(self.master, P.encode(P.Status(state=0, protocol_version=self.version), version=self.version))
            except OSError:
                pass  # nobody has the slave open yet
            time.sleep(0.05)

    def close(self):
        self.stop = True
        self.thread.join(2)
        os.close(self.master)


@pytest.mark.parametrize("version", [M.PROTOCOL_VERSION - 1, M.PROTOCOL_VERSION + 1], ids=["older", "newer"])
def test_refuses_a_firmware_of_another_protocol_version(version):
    """An older firmware (protocol 1: gains without the command low-pass) or a newer one: nothing is sent."""
    H.require_pty()
    peer = _ForeignDue(version)
    link = Link(open_port(peer.path))
    try:
        with pytest.raises(DeployError, match=f"speaks protocol version {version}, this host speaks {M.PROTOCOL_VERSION}"):
            deploy(link, gains_message(io.recommended_gains(), io.load_scenario(
                os.path.join(os.path.dirname(io.__file__), "data", "table4_set1.toml"))[1]), save=False)
        assert link.decoder.accepted == 0 and link.decoder.reasons["version"] > 0
        sent = link.sent
    finally:
        link.close()
        peer.close()
    assert sent == 0  # nothing was sent to a firmware of another version


def test_port_auto_finds_the_due_native_port(monkeypatch):
    from types import SimpleNamespace

    from serial.tools import list_ports

    from jaxauv.hil.link import find_due

    ports = [SimpleNamespace(device="/dev/ttyUSB0", vid=0x0403, pid=0x6001),
             SimpleNamespace(device="/dev/ttyACM1", vid=0x2341, pid=0x003D),
             SimpleNamespace(device="/dev/ttyACM2", vid=0x2341, pid=0x003E)]
    monkeypatch.setattr(list_ports, "comports", lambda: ports)
    assert find_due() == "/dev/ttyACM2"
    monkeypatch.setattr(list_ports, "comports", lambda: ports[:2])
    with pytest.raises(io.ConfigError, match="ttyACM1 is the Due's programming port"):
        find_due()


def test_derivative_from_rate_on_the_hardware_paths(tmp_path, capsys):
    """The firmware and the host loop take the derivative from the measured rate: deploy's validation and the
    HIL world accept it and GAINS_SET carries the axes (RATE_AXES bits); what still cannot run, a sway or
    heave rate without the Kalman velocity, is refused by each with one line naming file and key."""
    import dataclasses

    from jaxauv.hil.models import World

    with open(os.path.join(os.path.dirname(io.__file__), "data", "table4_set1.toml")) as fh:
        text = fh.read()
    f = tmp_path / "rated.toml"
    f.write_text(text.replace('logic = "hard"', 'logic = "hard"\nderivative_from_rate = ["pitch", "yaw"]'))
    vehicle, scen, seed = io.load_scenario_with_seed(f)
    assert scen.derivative_from_rate == (False, False, False, True, True)
    validate(io.recommended_gains(), scen, "g.json", str(f))
    msg = gains_message(io.recommended_gains(), scen)
    assert msg.rate_axes == M.RATE_AXES["pitch"] | M.RATE_AXES["yaw"] == 24
    (back,) = P.Decoder().feed(P.encode(msg))  # the field travels (protocol 3)
    assert back == msg and back.rate_axes == 24
    w = World(vehicle, io.recommended_gains(), scen, seed, where=str(f))
    assert w.controller_from_message(msg).derivative_from_rate == scen.derivative_from_rate
    # without the Kalman estimator there is no sway rate
    raw = dataclasses.replace(scen, derivative_from_rate=(False, True, False, False, False),
                              sensors=dataclasses.replace(scen.sensors, estimator="raw"))
    with pytest.raises(io.ConfigError, match=r"rated.toml: \[controller\] derivative_from_rate: .*Kalman"):
        validate(io.recommended_gains(), raw, "g.json", str(f))
    with pytest.raises(io.ConfigError, match=r"rated.toml: \[controller\] derivative_from_rate: .*Kalman"):
        World(vehicle, io.recommended_gains(), raw, seed, where=str(f))
    g = tmp_path / "raw.toml"
    g.write_text(text.replace('logic = "hard"', 'logic = "hard"\nderivative_from_rate = ["sway"]')
                 .replace('estimator = "kalman"', 'estimator = "raw"'))
    path = _gains_file(tmp_path, lambda d: None)
    for argv in (["deploy", path, "--scenario", str(g)], ["hil", "--scenario", str(g), "--out", str(tmp_path / "o")]):
        assert main(argv + ["--port", str(tmp_path / "nope")]) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and f"{g}: [controller] derivative_from_rate" in err, err
    assert not (tmp_path / "o").exists()

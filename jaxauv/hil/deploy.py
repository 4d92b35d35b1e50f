"""``jaxauv deploy G.json --port URL [--save]``: check gains, upload them to the Due, read them back.

Validation comes first and sends nothing when it fails (one line naming the
file and key, exit status 2): finite numbers, the five axes, P, I, D >= 0
(the switching logic takes the command's sign as the direction: a negative
gain reverses an axis), N Ts inside the derivative filter's stable range
(0, 2), and the controller options the firmware supports (hard logic only;
an output limit in (0, 1]; command low-pass time constants finite, in [0, 60] s).

Then: the Due must answer in this host's protocol version and be disarmed;
GAINS_SET, the GAINS_ACK read back is compared field by field and by CRC;
with ``--save`` GAINS_SAVE persists them (a firmware upload erases the
flash store, so gains are deployed again after every flashing).
"""

from __future__ import annotations

import math
import sys

import numpy as np

from ..io import ConfigError
from ..jets import AXES
from . import messages as M
from . import protocol as P
from .link import Link, LinkLost
from .models import gains_message

REPLY_TIMEOUT_S = 2.0
BOOT_TIMEOUT_S = 5.0


def validate(gains, scenario, path: str, scenario_path: str = "scenario") -> None:
    """Raise ConfigError naming the file (``path`` for the gains, ``scenario_path`` for the controller
    options) and the key when the firmware must not get these gains."""
    period = float(np.asarray(scenario.control_period))
    for k in "PIDN":
        values = np.asarray(getattr(gains, k), np.float64)
        for axis, v in zip(AXES, values):
            if not math.isfinite(v):
                raise ConfigError(f"{path}: {axis}.{k}: must be finite, got {v}")
            if k in "PID" and v < 0:
                raise ConfigError(f"{path}: {axis}.{k}: must be >= 0 (the switching logic reads the command's "
                                  f"sign as the direction; a negative gain reverses the axis), got {v}")
            if k == "N" and not 0 < v * period < 2:
                raise ConfigError(f"{path}: {axis}.N: N*Ts = {v * period:.4g} is outside the derivative filter's "
                                  f"stable range (0, 2) at Ts = {period} s")
            if abs(v) > 3.0e38:
                raise ConfigError(f"{path}: {axis}.{k}: {v} does not fit a float32")
    if scenario.logic != "hard":
        raise ConfigError(f"{scenario_path}: [controller] logic: the firmware runs the hard switching logic only, "
                          f"got {scenario.logic!r}")
    rate = scenario.derivative_from_rate
    if (rate[1] or rate[2]) and (scenario.sensors is None or scenario.sensors.estimator != "kalman"):
        raise ConfigError(f"{scenario_path}: [controller] derivative_from_rate: the firmware's sway and heave "
                          "rates are the Kalman velocity; they need [sensors] estimator = \"kalman\"")
    if scenario.hold is not None:
        raise ConfigError(f"{scenario_path}: [controller] hold_band: the firmware has no hold mode; "
                          "leave the hold_* keys out")
    if scenario.command_filter is not None:
        taus = np.broadcast_to(np.asarray(scenario.command_filter, np.float64), (5,))
        for axis, tau in zip(AXES, taus):
            # the link carries 0 to 60 s; 0 passes the axis's PID output through
            if not (math.isfinite(tau) and 0.0 <= tau <= M.MAX_COMMAND_TAU_S):
                raise ConfigError(f"{scenario_path}: [controller] command_filter_s: {axis}: the firmware takes a "
                                  f"finite time constant in [0, {M.MAX_COMMAND_TAU_S:g}] s, got {tau}")
    limit = np.asarray(scenario.output_limit, np.float64).ravel()
    if not (np.all(limit == limit[0]) and 0 < limit[0] <= 1):
        raise ConfigError(f"{scenario_path}: [controller] output_limit: the firmware takes one limit in (0, 1], got {limit}")


def _check_float32(path) -> None:
    """A gain too large for a float32 names its key (the gains loader would only see an infinity)."""
    import json

    try:
        with open(path) as fh:
            doc = json.load(fh)
    except (OSError, ValueError):
        return  # the gains loader reports a missing or malformed file
    if not isinstance(doc, dict):
        return
    for axis, body in doc.items():
        for k, v in (body.items() if isinstance(body, dict) else ()):
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and abs(v) > 3.4e38:
                raise ConfigError(f"{path}: {axis}.{k}: {v} does not fit a float32 (the Due's number type)")


class DeployError(RuntimeError):
    pass


def deploy(link: Link, msg: P.GainsSet, *, save: bool, out=None) -> P.GainsAck:
    """Upload and read back (and save); raises :class:`DeployError` with a one-line reason."""
    out = sys.stdout if out is None else out
    # a board that resets on open sends STATUS when it has booted; ask as well, for one that does not
    status = link.wait_for(lambda m: isinstance(m, P.Status), BOOT_TIMEOUT_S / 2)
    if status is None and link.decoder.foreign_version is None:
        link.send(P.GainsGet(seq=link.next_seq("GAINS_GET")))
        status = link.wait_for(lambda m: isinstance(m, P.Status), BOOT_TIMEOUT_S / 2)
    if status is None:
        v = link.decoder.foreign_version
        if v is not None:
            raise DeployError(f"the firmware speaks protocol version {v}, this host speaks {M.PROTOCOL_VERSION}: "
                              f"refusing to deploy (flash firmware built from this version)")
        raise DeployError(f"no STATUS from the Due within {BOOT_TIMEOUT_S} s")
    if status.protocol_version != M.PROTOCOL_VERSION:
        raise DeployError(f"the firmware was built for protocol version {status.protocol_version}, this host "
                          f"speaks {M.PROTOCOL_VERSION}: refusing to deploy")
    if status.state != M.STATE["disarmed"]:
        raise DeployError("the Due is armed or in failsafe: disarm it before deploying gains")
    msg = P.GainsSet(**{**{f.name: getattr(msg, f.name) for f in M.BY_NAME["GAINS_SET"].fields},
                        "seq": link.next_seq("GAINS_SET")})
    link.send(msg)
    ack = link.wait_for(lambda m: isinstance(m, (P.GainsAck, P.Nak)), REPLY_TIMEOUT_S)
    if ack is None:
        raise DeployError(f"no GAINS_ACK within {REPLY_TIMEOUT_S} s")
    if isinstance(ack, P.Nak):
        reason = {v: k for k, v in M.NAK_REASON.items()}.get(ack.reason, ack.reason)
        raise DeployError(f"the Due refused the gains: {reason}")
    want = P.gains_crc(msg)
    same = all(getattr(ack, f.name) == getattr(msg, f.name) for f in M.BY_NAME["GAINS_SET"].fields)
    if ack.crc != want or P.gains_crc(ack) != want or not same:
        raise DeployError(f"read-back mismatch: sent CRC 0x{want:04X}, the Due reports 0x{ack.crc:04X}")
    print(f"deployed: gains CRC 0x{want:04X} read back and matching", file=out)
    if not save:
        print("not saved: the Due uses them until it resets (--save to persist them in flash)", file=out)
        return ack
    link.send(P.GainsSave(seq=link.next_seq("GAINS_SAVE"), crc=want))
    saved = link.wait_for(lambda m: isinstance(m, (P.GainsAck, P.Nak)), REPLY_TIMEOUT_S)
    if not isinstance(saved, P.GainsAck) or not saved.saved or saved.crc != want:
        raise DeployError(f"saving failed ({saved!r})")
    print("saved to flash. Note: a firmware upload erases saved gains; deploy them again after flashing.",
          file=out)
    return saved


def run(args) -> int:
    from .. import io
    from ..cli import _Fail, _builtin_scenario_path
    from .link import open_port

    path = args.scenario or _builtin_scenario_path()
    vehicle, scenario = io.load_scenario(path)
    _check_float32(args.gains)
    gains = io.load_gains(args.gains)
    validate(gains, scenario, args.gains, str(path))
    msg = gains_message(gains, scenario)
    link = Link(open_port(args.port, args.baud))
    try:
        deploy(link, msg, save=args.save)
    except (DeployError, LinkLost) as exc:
        raise _Fail(f"deploy: {args.port}: {exc}", 1) from None
    finally:
        link.close()
    return 0

"""The link's message definitions: the one table both sides are built from.

Each message is a name, an id, a direction and an ordered list of fields
(name, wire type, count, unit).  From this table come

* the Python message classes (small frozen dataclasses, :mod:`jaxauv.hil.protocol`),
* the payload layout (little-endian, packed, in field order),
* each message's schema byte (``crc_extra``): a CRC of the message's name and
  field list, which seeds the frame CRC, so peers built from different
  definitions reject each other's frames instead of misreading them,
* the C header the firmware includes (:mod:`jaxauv.hil.gen_header`).

Changing a field (its name, type, count or order) changes the schema byte;
changing the frame layout or the meaning of a field without changing its
declaration must bump :data:`PROTOCOL_VERSION`.

Floats on the wire are IEEE-754 binary32 and must be finite (the decoder
rejects a frame carrying NaN or infinity).  A "bool" is a u8 that must be 0
or 1.  Sonar ranges are whole millimetres, :data:`NO_ECHO` when the sonar
heard nothing.
"""

from __future__ import annotations

import dataclasses

PROTOCOL_VERSION = 3
"""Version byte of every frame header; a peer with another version is refused.  2: GAINS_SET and
GAINS_ACK carry the command low-pass (``command_tau_s`` and the ``command_filter`` option bit).  3: and the
axes whose derivative comes from the measured rate (``rate_axes``)."""

HEADER_FORMAT = "<BBHB"
"""version u8 | msg_id u8 | seq u16 | len u8 (payload length in bytes)."""
HEADER_SIZE = 5
CRC_SIZE = 2
MAX_PAYLOAD = 255

NO_ECHO = 0xFFFF
"""Sonar range value meaning "no echo" [mm]."""

N_PUMPS = 7
N_AXES = 5
N_SONARS = 3

#: wire type -> (struct code, size in bytes, C type)
WIRE_TYPES = {
    "u8": ("B", 1, "uint8_t"),
    "bool": ("B", 1, "uint8_t"),
    "u16": ("H", 2, "uint16_t"),
    "u32": ("I", 4, "uint32_t"),
    "i16": ("h", 2, "int16_t"),
    "f32": ("f", 4, "float"),
}


@dataclasses.dataclass(frozen=True)
class Field:
    name: str
    type: str
    count: int = 1
    unit: str = "-"
    doc: str = ""
    low: float | None = None
    """Smallest valid value (checked on encode and decode), None for the type's range."""
    high: float | None = None


@dataclasses.dataclass(frozen=True)
class MessageDef:
    name: str
    id: int
    direction: str
    """"due->host", "host->due" or "both"."""
    doc: str
    fields: tuple[Field, ...] = ()

    @property
    def payload_size(self) -> int:
        return sum(WIRE_TYPES[f.type][1] * f.count for f in self.fields)

    @property
    def struct_format(self) -> str:
        return "<" + "".join(f"{f.count}{WIRE_TYPES[f.type][0]}" for f in self.fields)

    @property
    def schema(self) -> str:
        """The text the schema byte is computed from: name, then "type name[count]" per field."""
        return " ".join([self.name] + [f"{f.type} {f.name}[{f.count}]" for f in self.fields])

    @property
    def crc_extra(self) -> int:
        """Schema byte: the two bytes of CRC-16/MCRF4XX of :attr:`schema` folded by XOR."""
        crc = crc16_mcrf4xx(self.schema.encode("ascii"))
        return (crc & 0xFF) ^ (crc >> 8)


def crc16_mcrf4xx(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/MCRF4XX (reflected poly 0x1021, init 0xFFFF, no final XOR); check value 0x6F91."""
    for byte in data:
        tmp = byte ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


# -------------------------------------------------------------- enumerations shared by both sides

#: Due link states (HEARTBEAT.state, STATUS.state)
STATE = {"disarmed": 0, "armed": 1, "failsafe": 2}
#: why the Due is in failsafe or disarmed (STATUS.cause)
CAUSE = {"none": 0, "boot": 1, "command_timeout": 2, "disarm": 3, "link_lost": 4, "baud_1200": 5,
         "watchdog": 6, "controller_fault": 7}
#: NAK.reason
NAK_REASON = {"unsupported": 1, "invalid_value": 2, "wrong_state": 3, "stale_seq": 4, "crc_mismatch": 5,
              "store_failed": 6}
#: ARM.mode / STATUS.mode: who computes the pump duties
MODE = {"tethered": 0, "onboard": 1}
#: SENSORS.flags bits
SENSOR_FLAGS = {"imu_stale": 1, "surge_valid": 2, "armed": 4, "failsafe": 8}
#: GAINS_SET.options bits (the controller options the firmware supports; unset bits are the alternatives;
#: command_filter unset: no command low-pass, the paper's controller, and command_tau_s must be all zero)
GAIN_OPTIONS = {"anti_windup": 1, "derivative_on_measurement": 2, "mixer_desaturate": 4, "actuation_thrust": 8,
                "form_parallel": 16, "command_filter": 32}
#: GAINS_SET.rate_axes bits, 1 << the axis's index in AXES: the axes whose derivative is taken from the measured
#: rate (the controller's derivative_from_rate); surge has no measured rate and its bit (1) is refused
RATE_AXES = {"sway": 2, "heave": 4, "pitch": 8, "yaw": 16}
#: the largest command low-pass time constant the link carries [s]
MAX_COMMAND_TAU_S = 60.0

_GAINS_FIELDS = (
    Field("P", "f32", N_AXES, "1/error unit", "proportional gains, AXES order"),
    Field("I", "f32", N_AXES, "1/(error unit s)", "integral gains"),
    Field("D", "f32", N_AXES, "s/error unit", "derivative gains"),
    Field("N", "f32", N_AXES, "1/s", "derivative filter coefficients"),
    Field("period_s", "f32", 1, "s", "controller sample time Ts", low=0.0),
    Field("output_limit", "f32", 1, "-", "PID output saturation, fraction of full flow", low=0.0),
    Field("options", "u8", 1, "-", "GAIN_OPTIONS bits"),
    Field("command_tau_s", "f32", N_AXES, "s", "command low-pass time constants (0 passes the PID output "
          "through); all 0 without the command_filter option", low=0.0, high=MAX_COMMAND_TAU_S),
    Field("rate_axes", "u8", 1, "-", "RATE_AXES bits: the axes whose derivative is the filtered measured rate "
          "(needs the derivative_on_measurement option; sway and heave need the Kalman estimator)"),
)

MESSAGES: tuple[MessageDef, ...] = (
    MessageDef("HEARTBEAT", 1, "both", "Proof of life, sent by the thread that runs the loop, once per period.", (
        Field("uptime_ms", "u32", 1, "ms", "sender's clock"),
        Field("state", "u8", 1, "-", "STATE of the sender's loop"),
    )),
    MessageDef("SENSORS", 2, "both",
               "One period's raw readings (Due to host; host to Due when the plant runs on the host).", (
        Field("due_time_ms", "u32", 1, "ms", "Due clock at the reading"),
        Field("attitude_rad", "f32", 3, "rad", "BNO055 (roll, pitch, yaw) relative to its reset"),
        Field("rates_radps", "f32", 3, "rad/s", "body rates (p, q, r)"),
        Field("accel_mps2", "f32", 3, "m/s^2", "body-frame linear acceleration, gravity removed"),
        Field("imu_calibration", "u8", 1, "-", "BNO055 CALIB_STAT: sys|gyro|accel|mag, 2 bits each"),
        Field("imu_age_ms", "u16", 1, "ms", "age of the IMU sample"),
        Field("range_mm", "u16", N_SONARS, "mm", "sonar ranges Da, Db, Dc; NO_ECHO when none"),
        Field("surge_mps", "f32", 1, "m/s", "surge speed reading"),
        Field("flags", "u8", 1, "-", "SENSOR_FLAGS bits"),
    )),
    MessageDef("COMMAND", 3, "host->due", "Pump duties for this period; its seq must increase.", (
        Field("armed", "bool", 1, "-", "false: pumps off"),
        Field("duty", "f32", N_PUMPS, "-", "duty per pump, fraction of full flow", low=0.0, high=1.0),
    )),
    MessageDef("STATUS", 4, "due->host", "Link and failsafe state, once per second and on request (GAINS_GET).", (
        Field("state", "u8", 1, "-", "STATE"),
        Field("cause", "u8", 1, "-", "CAUSE of the last disarm or failsafe"),
        Field("mode", "u8", 1, "-", "MODE"),
        Field("accepted", "u32", 1, "-", "frames accepted"),
        Field("rejected", "u32", 1, "-", "frames rejected (CRC, length, version, id)"),
        Field("overruns", "u32", 1, "-", "control periods that missed their deadline"),
        Field("firmware_version", "u16", 1, "-", "firmware build"),
        Field("protocol_version", "u8", 1, "-", "PROTOCOL_VERSION the firmware was built with"),
        Field("gains_crc", "u16", 1, "-", "CRC-16/MCRF4XX of the GAINS_SET payload in use"),
    )),
    MessageDef("ARM", 5, "host->due", "Arm; the pumps run only once a fresh command stream follows.", (
        Field("mode", "u8", 1, "-", "MODE"),
    )),
    MessageDef("DISARM", 6, "host->due", "Pumps off, disarmed.", ()),
    MessageDef("GAINS_SET", 7, "host->due", "Gains and options for the onboard controller (disarmed only).",
               _GAINS_FIELDS),
    MessageDef("GAINS_GET", 8, "host->due", "Ask for GAINS_ACK (the gains in use) and STATUS.", ()),
    MessageDef("GAINS_ACK", 9, "due->host", "The gains in use, read back.", _GAINS_FIELDS + (
        Field("crc", "u16", 1, "-", "CRC-16/MCRF4XX of the gains payload (the fields above)"),
        Field("saved", "bool", 1, "-", "whether they are the ones in the flash store"),
    )),
    MessageDef("GAINS_SAVE", 10, "host->due", "Persist the gains in use to flash (erased by a firmware upload).", (
        Field("crc", "u16", 1, "-", "CRC the host expects the gains in use to have"),
    )),
    MessageDef("NAK", 11, "due->host", "A valid frame the Due refused.", (
        Field("msg_id", "u8", 1, "-", "id of the refused message"),
        Field("refused_seq", "u16", 1, "-", "its seq"),
        Field("reason", "u8", 1, "-", "NAK_REASON"),
    )),
    MessageDef("SETPOINT", 12, "host->due", "Setpoints of the onboard controller; in onboard mode its stream "
               "is the command stream the failsafe watches.", (
        Field("setpoint", "f32", N_AXES, "SI", "AXES order: m/s, m, m, rad, rad"),
    )),
    MessageDef("ACTUATORS", 13, "due->host", "What the Due drives this period and, in onboard mode, what its "
               "estimator measured.", (
        Field("armed", "bool", 1, "-", "pumps enabled"),
        Field("state", "u8", 1, "-", "STATE"),
        Field("duty", "f32", N_PUMPS, "-", "duty per pump", low=0.0, high=1.0),
        Field("measurement", "f32", N_AXES, "SI", "onboard estimate, AXES order (zeros when tethered)"),
        Field("faults", "u16", 1, "-", "controller samples with non-finite values"),
    )),
)

BY_NAME = {m.name: m for m in MESSAGES}
BY_ID = {m.id: m for m in MESSAGES}


def _check_table():
    ids = [m.id for m in MESSAGES]
    if len(set(ids)) != len(ids) or len(BY_NAME) != len(MESSAGES):
        raise ValueError("message ids and names must be unique")
    for m in MESSAGES:
        if not 0 < m.id < 256 or m.payload_size > MAX_PAYLOAD:
            raise ValueError(f"{m.name}: id {m.id} or payload {m.payload_size} B out of range")


_check_table()

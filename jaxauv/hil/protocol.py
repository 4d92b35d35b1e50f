"""Frames of the Due link: encode a message, decode a byte stream.

A frame on the wire is ``COBS(header | payload | crc) 0x00``:

* header ``version u8 | msg_id u8 | seq u16 | len u8``, little-endian;
* payload: the message's fields packed little-endian in declaration order
  (:mod:`jaxauv.hil.messages`);
* crc: CRC-16/MCRF4XX, little-endian, computed over header and payload with
  the register first fed the message's schema byte (``crc_extra``).

``encode(message) -> bytes`` gives one whole frame with its delimiter.
:class:`Decoder` takes bytes as they arrive and returns the messages of the
frames that pass every check (COBS, length, version, id, CRC, field ranges,
finite floats); it counts ``accepted`` and ``rejected`` and never raises on
input.

The message classes are frozen dataclasses built from the definition table,
one per message, named in CamelCase (``COMMAND`` -> :class:`Command`); each
has ``seq`` (the header's sequence number) first, then its fields.  Array
fields are tuples.
"""

from __future__ import annotations

import dataclasses
import math
import struct

from cobs import cobs

from .messages import (BY_ID, BY_NAME, CRC_SIZE, HEADER_FORMAT, HEADER_SIZE, MESSAGES, PROTOCOL_VERSION,
                       WIRE_TYPES, MessageDef, crc16_mcrf4xx)

_INT_RANGE = {"u8": (0, 0xFF), "bool": (0, 1), "u16": (0, 0xFFFF), "u32": (0, 0xFFFFFFFF),
              "i16": (-0x8000, 0x7FFF)}
_F32_MAX = 3.4028234663852886e38
_F32 = struct.Struct("<f")
MAX_FRAME = HEADER_SIZE + 255 + CRC_SIZE
"""Longest unencoded frame [bytes]."""
MAX_ENCODED = MAX_FRAME + MAX_FRAME // 254 + 2
"""Longest COBS-encoded frame with its delimiter [bytes]."""


def _class_name(name: str) -> str:
    return "".join(part.capitalize() for part in name.split("_"))


def _check_value(mdef: MessageDef, f, value):
    """The value of field ``f`` in its Python form, or ValueError naming the message and field."""
    where = f"{mdef.name}.{f.name}"
    values = value if f.count > 1 else (value,)
    if f.count > 1:
        if not isinstance(value, (tuple, list)) or len(value) != f.count:
            raise ValueError(f"{where}: expected {f.count} values, got {value!r}")
    out = []
    for v in values:
        if f.type == "f32":
            if isinstance(v, bool) or not isinstance(v, (int, float)) and not hasattr(v, "__float__"):
                raise ValueError(f"{where}: expected a number, got {v!r}")
            v = float(v)
            if not math.isfinite(v) or abs(v) > _F32_MAX:
                raise ValueError(f"{where}: must be finite (float32), got {v}")
            if f.low is not None and v < f.low or f.high is not None and v > f.high:
                raise ValueError(f"{where}: {v} outside [{f.low}, {f.high}] {f.unit}")
            v = _F32.unpack(_F32.pack(v))[0]  # the value the wire carries, so a round trip is exact
        elif f.type == "bool":
            if v not in (0, 1) or isinstance(v, float):
                raise ValueError(f"{where}: expected true or false, got {v!r}")
            v = bool(v)
        else:
            if isinstance(v, bool) or not isinstance(v, int):
                try:
                    if int(v) != v:
                        raise ValueError
                    v = int(v)
                except (TypeError, ValueError):
                    raise ValueError(f"{where}: expected an integer, got {v!r}") from None
            lo, hi = _INT_RANGE[f.type]
            if not lo <= v <= hi:
                raise ValueError(f"{where}: {v} outside {f.type} range [{lo}, {hi}]")
        if f.low is not None and v < f.low or f.high is not None and v > f.high:
            raise ValueError(f"{where}: {v} outside [{f.low}, {f.high}] {f.unit}")
        out.append(v)
    return tuple(out) if f.count > 1 else out[0]


def _make_class(mdef: MessageDef):
    def post_init(self):
        if isinstance(self.seq, bool) or not isinstance(self.seq, int) or not 0 <= self.seq <= 0xFFFF:
            raise ValueError(f"{mdef.name}.seq: expected an integer in [0, 65535], got {self.seq!r}")
        for f in mdef.fields:
            object.__setattr__(self, f.name, _check_value(mdef, f, getattr(self, f.name)))

    def default(f):
        if f.count > 1:
            return dataclasses.field(default=(0.0 if f.type == "f32" else 0,) * f.count)
        return dataclasses.field(default=0.0 if f.type == "f32" else (False if f.type == "bool" else 0))

    spec = [("seq", int, dataclasses.field(default=0))]
    spec += [(f.name, tuple if f.count > 1 else (float if f.type == "f32" else bool if f.type == "bool" else int),
              default(f)) for f in mdef.fields]
    cls = dataclasses.make_dataclass(_class_name(mdef.name), spec, frozen=True,
                                     namespace={"__post_init__": post_init, "definition": mdef})
    cls.__module__ = __name__
    cls.__doc__ = f"{mdef.name} (id {mdef.id}, {mdef.direction}): {mdef.doc}"
    return cls


CLASSES = {m.name: _make_class(m) for m in MESSAGES}
_BY_CLASS = {cls: BY_NAME[name] for name, cls in CLASSES.items()}

Heartbeat = CLASSES["HEARTBEAT"]
Sensors = CLASSES["SENSORS"]
Command = CLASSES["COMMAND"]
Status = CLASSES["STATUS"]
Arm = CLASSES["ARM"]
Disarm = CLASSES["DISARM"]
GainsSet = CLASSES["GAINS_SET"]
GainsGet = CLASSES["GAINS_GET"]
GainsAck = CLASSES["GAINS_ACK"]
GainsSave = CLASSES["GAINS_SAVE"]
Nak = CLASSES["NAK"]
Setpoint = CLASSES["SETPOINT"]
Actuators = CLASSES["ACTUATORS"]


def pack_payload(message) -> bytes:
    """The message's payload bytes (fields little-endian, in order)."""
    mdef = _BY_CLASS[type(message)]
    flat = []
    for f in mdef.fields:
        v = getattr(message, f.name)
        flat.extend(v if f.count > 1 else (v,))
    return struct.pack(mdef.struct_format, *[int(v) if isinstance(v, bool) else v for v in flat])


def frame_crc(mdef: MessageDef, body: bytes) -> int:
    """CRC of header + payload, the register seeded with the message's schema byte."""
    return crc16_mcrf4xx(body, crc16_mcrf4xx(bytes([mdef.crc_extra])))


def encode(message, *, version: int = PROTOCOL_VERSION) -> bytes:
    """One whole frame, COBS-encoded, ending in the 0x00 delimiter.

    ``version`` is for tests that play a peer speaking another protocol.
    """
    try:
        mdef = _BY_CLASS[type(message)]
    except KeyError:
        raise TypeError(f"not a protocol message: {message!r}") from None
    payload = pack_payload(message)
    body = struct.pack(HEADER_FORMAT, version, mdef.id, message.seq, len(payload)) + payload
    return cobs.encode(body + struct.pack("<H", frame_crc(mdef, body))) + b"\x00"


def _unpack(mdef: MessageDef, seq: int, payload: bytes):
    flat = struct.unpack(mdef.struct_format, payload)
    kwargs, i = {}, 0
    for f in mdef.fields:
        kwargs[f.name] = tuple(flat[i:i + f.count]) if f.count > 1 else flat[i]
        i += f.count
    return CLASSES[mdef.name](seq=seq, **kwargs)


REJECT_REASONS = ("cobs", "short", "version", "unknown_id", "length", "crc", "value", "overflow")


class Decoder:
    """Bytes in, messages out.  ``feed(data) -> list`` of the messages completed by ``data``.

    Counters: ``accepted``, ``rejected`` and ``reasons`` (rejections per
    :data:`REJECT_REASONS`).  ``foreign_version`` is the version byte of the
    last frame refused for its version (a peer built for another protocol),
    None if none.  Empty frames (delimiters back to back) are idle line, not
    errors.  A run of bytes longer than any frame without a delimiter is
    dropped and counted once.
    """

    def __init__(self):
        self.accepted = 0
        self.rejected = 0
        self.reasons = {r: 0 for r in REJECT_REASONS}
        self.foreign_version: int | None = None
        self._buf = bytearray()
        self._overflow = False

    def _reject(self, reason):
        self.rejected += 1
        self.reasons[reason] += 1
        return None

    def feed(self, data: bytes) -> list:
        out = []
        start = 0
        while True:
            end = data.find(b"\x00", start)
            if end < 0:
                chunk = data[start:]
                if not self._overflow:
                    self._buf += chunk
                    if len(self._buf) > MAX_ENCODED:
                        self._buf.clear()
                        self._overflow = True
                        self._reject("overflow")
                return out
            if self._overflow:  # the tail of an over-long run: resynchronise at this delimiter
                self._overflow = False
                self._buf.clear()
            else:
                self._buf += data[start:end]
                frame = bytes(self._buf)
                self._buf.clear()
                if frame:
                    msg = self._decode(frame)
                    if msg is not None:
                        out.append(msg)
            start = end + 1

    def _decode(self, frame: bytes):
        if len(frame) > MAX_ENCODED:
            return self._reject("overflow")
        try:
            raw = cobs.decode(frame)
        except cobs.DecodeError:
            return self._reject("cobs")
        if len(raw) < HEADER_SIZE + CRC_SIZE:
            return self._reject("short")
        version, msg_id, seq, length = struct.unpack_from(HEADER_FORMAT, raw)
        if version != PROTOCOL_VERSION:
            self.foreign_version = version
            return self._reject("version")
        mdef = BY_ID.get(msg_id)
        if mdef is None:
            return self._reject("unknown_id")
        if length != mdef.payload_size or len(raw) != HEADER_SIZE + length + CRC_SIZE:
            return self._reject("length")
        body = raw[:HEADER_SIZE + length]
        (crc,) = struct.unpack_from("<H", raw, HEADER_SIZE + length)
        if crc != frame_crc(mdef, body):
            return self._reject("crc")
        try:
            msg = _unpack(mdef, seq, body[HEADER_SIZE:])
        except ValueError:  # NaN, out-of-range duty, a bool that is not 0/1
            return self._reject("value")
        self.accepted += 1
        return msg


def message_definition(message_or_class) -> MessageDef:
    """The :class:`~jaxauv.hil.messages.MessageDef` of a message or message class."""
    cls = message_or_class if isinstance(message_or_class, type) else type(message_or_class)
    return _BY_CLASS[cls]


__all__ = ["encode", "Decoder", "CLASSES", "pack_payload", "frame_crc", "message_definition", "gains_crc",
           *[_class_name(m.name) for m in MESSAGES], "WIRE_TYPES"]


GAINS_BLOCK_SIZE = BY_NAME["GAINS_SET"].payload_size
"""Bytes of the gains block: the GAINS_SET payload, which GAINS_ACK repeats first."""


def gains_crc(message) -> int:
    """CRC-16/MCRF4XX (plain, init 0xFFFF) of the gains block of a GAINS_SET or GAINS_ACK."""
    return crc16_mcrf4xx(pack_payload(message)[:GAINS_BLOCK_SIZE])

"""The Due link's frames: CRC, round trips, the schema byte, the generated C header, decoder fuzz."""

import os
import random
import struct
import subprocess
import sys

import pytest
from cobs import cobs
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxauv.hil import gen_header, messages as M, protocol as P

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_crc_check_value():
    # the catalogue check value of CRC-16/MCRF4XX, and its reflected 0x1021 recurrence bit by bit
    assert M.crc16_mcrf4xx(b"123456789") == 0x6F91

    def bitwise(data, crc=0xFFFF):
        for byte in data:
            crc ^= byte
            for _ in range(8):
                crc = (crc >> 1) ^ 0x8408 if crc & 1 else crc >> 1
        return crc
    rng = random.Random(1)
    for n in (0, 1, 7, 64, 255):
        data = bytes(rng.randrange(256) for _ in range(n))
        assert M.crc16_mcrf4xx(data) == bitwise(data)


def test_frame_layout_by_hand():
    """A COMMAND frame built from the documented layout, independently of encode()."""
    msg = P.Command(seq=0x1234, armed=True, duty=(0.0, 0.25, 0.5, 0.75, 1.0, 0.125, 0.0))
    payload = struct.pack("<B7f", 1, *msg.duty)
    header = bytes([M.PROTOCOL_VERSION, 3, 0x34, 0x12, len(payload)])
    crc = M.crc16_mcrf4xx(header + payload, M.crc16_mcrf4xx(bytes([M.BY_NAME["COMMAND"].crc_extra])))
    expected = cobs.encode(header + payload + struct.pack("<H", crc)) + b"\x00"
    frame = P.encode(msg)
    assert frame == expected
    assert frame.count(0) == 1 and frame[-1] == 0
    assert len(payload) == M.BY_NAME["COMMAND"].payload_size == 29


def test_schema_byte_separates_definitions():
    """A peer whose COMMAND has one field changed computes another schema byte and rejects our frames."""
    mine = M.BY_NAME["COMMAND"]
    other = M.MessageDef(mine.name, mine.id, mine.direction, mine.doc,
                         (mine.fields[0], M.Field("duty_pct", "f32", 7)))
    assert other.payload_size == mine.payload_size and other.crc_extra != mine.crc_extra
    body = P.cobs.decode(P.encode(P.Command(seq=1, armed=True, duty=(0.5,) * 7))[:-1])
    (crc,) = struct.unpack("<H", body[-2:])
    assert crc == P.frame_crc(mine, body[:-2]) != P.frame_crc(other, body[:-2])
    # every message's schema byte is distinct from the others' here (not required, but a cheap check
    # that the schema text carries the name)
    assert len({m.schema for m in M.MESSAGES}) == len(M.MESSAGES)


def _value(draw, f):
    def one():
        if f.type == "f32":
            lo = -1e6 if f.low is None else f.low
            hi = 1e6 if f.high is None else f.high
            return draw(st.floats(lo, hi, allow_nan=False, width=32))
        if f.type == "bool":
            return draw(st.booleans())
        lo, hi = P._INT_RANGE[f.type]
        return draw(st.integers(lo, hi))
    return tuple(one() for _ in range(f.count)) if f.count > 1 else one()


@st.composite
def messages(draw):
    mdef = draw(st.sampled_from(M.MESSAGES))
    kwargs = {f.name: _value(draw, f) for f in mdef.fields}
    return P.CLASSES[mdef.name](seq=draw(st.integers(0, 0xFFFF)), **kwargs)


@settings(max_examples=300, deadline=None)
@given(st.lists(messages(), min_size=1, max_size=6), st.integers(1, 40))
def test_round_trip_any_split(msgs, chunk):
    """Messages survive encode -> bytes cut anywhere -> feed, exactly (the values are float32 already)."""
    stream = b"".join(P.encode(m) for m in msgs)
    d = P.Decoder()
    out = []
    for i in range(0, len(stream), chunk):
        out += d.feed(stream[i:i + chunk])
    assert out == msgs
    assert (d.accepted, d.rejected) == (len(msgs), 0)


def test_refuses_to_encode_bad_values():
    with pytest.raises(ValueError, match="COMMAND.duty"):
        P.Command(seq=1, armed=True, duty=(0.5,) * 6)
    with pytest.raises(ValueError, match="outside"):
        P.Command(seq=1, armed=True, duty=(0.5,) * 6 + (1.01,))
    with pytest.raises(ValueError, match="finite"):
        P.Setpoint(seq=1, setpoint=(0.0, float("nan"), 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="seq"):
        P.Command(seq=70000, armed=True, duty=(0.0,) * 7)


def test_decoder_rejects_each_check():
    good = P.encode(P.Command(seq=3, armed=True, duty=(0.5,) * 7))
    raw = bytearray(cobs.decode(good[:-1]))

    def reframe(body, fix_crc=True, mdef=M.BY_NAME["COMMAND"]):
        body = bytes(body[:-2])
        crc = P.frame_crc(mdef, body) if fix_crc else struct.unpack("<H", bytes(raw[-2:]))[0]
        return cobs.encode(body + struct.pack("<H", crc)) + b"\x00"

    cases = {}
    v = bytearray(raw); v[0] = 9
    cases["version"] = reframe(v)
    v = bytearray(raw); v[1] = 200
    cases["unknown_id"] = reframe(v)
    v = bytearray(raw); v[4] = 28
    cases["length"] = reframe(v)
    v = bytearray(raw); v[7] ^= 0x10
    cases["crc"] = reframe(v, fix_crc=False)
    v = bytearray(raw); v[6:10] = struct.pack("<f", float("nan"))
    cases["value"] = reframe(v)  # a valid CRC over a NaN duty: still refused
    v = bytearray(raw); v[5] = 2
    cases["value2"] = reframe(v)  # armed must be 0 or 1
    cases["short"] = cobs.encode(b"\x01\x03") + b"\x00"
    cases["cobs"] = b"\x09\x01\x02\x00"
    for name, frame in cases.items():
        d = P.Decoder()
        assert d.feed(frame) == [], name
        assert (d.accepted, d.rejected) == (0, 1), name
        assert d.reasons[name.rstrip("2")] == 1, name
    d = P.Decoder()
    d.feed(cases["version"])
    assert d.foreign_version == 9
    # an over-long run without a delimiter is dropped once and the next frame still decodes
    d = P.Decoder()
    assert d.feed(b"\x01" * (P.MAX_ENCODED + 10)) == []
    assert d.feed(b"\x01" * 50 + b"\x00" + good) == [P.Command(seq=3, armed=True, duty=(0.5,) * 7)]
    assert d.reasons["overflow"] == 1 and d.accepted == 1
    # idle delimiters are not errors
    d = P.Decoder()
    assert d.feed(b"\x00\x00" + good + b"\x00") != [] and d.rejected == 0


def _mutate(rng, frame):
    """A corrupted copy of a frame (without its delimiter): bit flips, truncation, insertion or garbage."""
    kind = rng.randrange(5)
    b = bytearray(frame)
    if kind == 0:  # 1-3 bit flips
        for _ in range(rng.randint(1, 3)):
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
    elif kind == 1:  # truncated
        b = b[:rng.randrange(len(b))]
    elif kind == 2:  # a byte dropped or inserted
        i = rng.randrange(len(b))
        if rng.random() < 0.5:
            del b[i]
        else:
            b.insert(i, rng.randrange(256))
    elif kind == 3:  # a burst of random bytes over part of it
        i = rng.randrange(len(b))
        for j in range(i, min(len(b), i + rng.randint(1, 8))):
            b[j] = rng.randrange(256)
    else:  # pure garbage of a plausible length
        b = bytearray(rng.randrange(256) for _ in range(rng.randint(1, 120)))
    return bytes(b)


def _random_message(rng):
    mdef = rng.choice(M.MESSAGES)
    kwargs = {}
    for f in mdef.fields:
        def one():
            if f.type == "f32":
                lo = -100.0 if f.low is None else f.low
                hi = 100.0 if f.high is None else f.high
                return rng.uniform(lo, hi)
            if f.type == "bool":
                return rng.random() < 0.5
            return rng.randint(*P._INT_RANGE[f.type])
        kwargs[f.name] = tuple(one() for _ in range(f.count)) if f.count > 1 else one()
    return P.CLASSES[mdef.name](seq=rng.randrange(0x10000), **kwargs)


def _fuzz(n, seed):
    """Feed n corrupted frames, each followed by a good one; count what comes out.

    The messages come from a pool of 500 random ones (building and encoding
    them is most of the cost); the mutations are drawn fresh for every frame.
    """
    rng = random.Random(seed)
    pool = [(m, P.encode(m)) for m in (_random_message(rng) for _ in range(500))]
    d = P.Decoder()
    wrong = good = 0
    for _ in range(n):
        i = rng.randrange(len(pool))
        msg, frame = pool[i]
        bad = _mutate(rng, frame[:-1])
        marker, marker_frame = pool[(i + 1 + rng.randrange(len(pool) - 1)) % len(pool)]
        out = d.feed(bad + b"\x00" + marker_frame)
        # whatever comes out must be an intact message: the marker, or the original when the mutation
        # left its bytes whole between delimiters (e.g. a 0x00 inserted in front of it)
        intact = frame[:-1] in bad.split(b"\x00")
        for m in out:
            if m == marker:
                good += 1
            elif not (m == msg and intact):
                wrong += 1
    return d, wrong, good


def test_fuzz_seeded_small():
    d, wrong, good = _fuzz(5000, seed=7)
    assert wrong == 0
    assert good == 5000  # the decoder resynchronises at every delimiter
    assert d.rejected >= 4500  # nearly every mutation is caught (the rest leave the frame intact)


@pytest.mark.slow
def test_fuzz_seeded_corpus_1e5():
    d, wrong, good = _fuzz(100_000, seed=2026)
    print(f"\nfuzz: 100000 corrupted frames, {d.rejected} rejected, {wrong} corrupted accepted, "
          f"reasons {d.reasons}")
    assert wrong == 0 and good == 100_000


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=400))
def test_fuzz_random_bytes(data):
    d = P.Decoder()
    for m in d.feed(data):  # random bytes must never raise; what passes every check is a well-formed message
        assert P.encode(m)


@settings(max_examples=300, deadline=None)
@given(messages(), st.data())
def test_fuzz_bit_flips(msg, data):
    frame = bytearray(P.encode(msg)[:-1])
    flips = data.draw(st.lists(st.integers(0, 8 * len(frame) - 1), min_size=1, max_size=3, unique=True))
    for bit in flips:
        frame[bit // 8] ^= 1 << (bit % 8)
    d = P.Decoder()
    out = d.feed(bytes(frame) + b"\x00")
    assert out == [] and d.accepted == 0 and d.rejected >= 1


@settings(max_examples=300, deadline=None)
@given(messages(), messages(), st.data())
def test_fuzz_truncated_frame_then_a_good_one(msg, after, data):
    """A frame cut short (the line dropped its tail) is rejected and the next frame still decodes."""
    frame = P.encode(msg)[:-1]
    cut = data.draw(st.integers(1, len(frame) - 1))
    d = P.Decoder()
    assert d.feed(frame[:cut] + b"\x00" + P.encode(after)) == [after]
    assert d.rejected == 1 and d.accepted == 1


def test_generated_header_is_current():
    path = os.path.join(ROOT, gen_header.DEFAULT_PATH)
    with open(path) as fh:
        committed = fh.read()
    assert committed == gen_header.render(), f"{path} is stale: run `{gen_header.COMMAND}`"
    assert committed.splitlines()[0].startswith("/* GENERATED by `python -m jaxauv.hil.gen_header")
    for m in M.MESSAGES:
        assert f"#define JAXAUV_MSG_{m.name}_CRC_EXTRA 0x{m.crc_extra:02X}u" in committed


def test_core_does_not_import_serial():
    """Importing jaxauv and running a simulation loads neither pyserial nor the hardware package."""
    code = ("import sys, jax, jaxauv\n"
            "v = jaxauv.paper_vehicle(); s = jaxauv.make_scenario(duration=0.5)\n"
            "jaxauv.simulate(v, jaxauv.recommended_gains(), s)\n"
            "bad = sorted(m for m in sys.modules if m == 'serial' or m.startswith(('serial.', 'jaxauv.hil', 'cobs')))\n"
            "print(bad); sys.exit(1 if bad else 0)\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                       env={**os.environ, "PYTHONPATH": ROOT})
    assert r.returncode == 0, r.stdout + r.stderr


def test_protocol_document_lists_the_definition():
    """hardware/PROTOCOL.md's message table is the definition's (ids, directions, sizes, schema bytes)."""
    with open(os.path.join(ROOT, "hardware", "PROTOCOL.md")) as fh:
        doc = fh.read()
    for m in M.MESSAGES:
        row = f"| {m.name} | {m.id} | {m.direction} | {m.payload_size} | 0x{m.crc_extra:02X} |"
        assert row in doc, row
    assert f"now {M.PROTOCOL_VERSION})" in doc


_C_PROGRAM = r"""
#include <stdio.h>
#include "jaxauv_protocol.h"
static void frame(uint8_t id, uint8_t len, uint8_t extra, uint16_t seq, const uint8_t *payload)
{
    uint8_t buf[JAXAUV_MAX_FRAME];
    buf[0] = JAXAUV_PROTOCOL_VERSION; buf[1] = id; jaxauv_put_u16(buf + 2, seq); buf[4] = len;
    memcpy(buf + JAXAUV_HEADER_SIZE, payload, len);
    uint16_t crc = jaxauv_crc16(jaxauv_crc16_byte(0xFFFFu, extra), buf, JAXAUV_HEADER_SIZE + (uint32_t)len);
    jaxauv_put_u16(buf + JAXAUV_HEADER_SIZE + len, crc);
    for (uint32_t i = 0; i < JAXAUV_HEADER_SIZE + (uint32_t)len + 2u; ++i) printf("%02x", buf[i]);
    printf("\n");
}
int main(void)
{
    uint8_t p[JAXAUV_MAX_PAYLOAD];
    jaxauv_command_t c = {0};
    c.seq = 0x1234u; c.armed = 1u;
    for (int i = 0; i < 7; ++i) c.duty[i] = 0.125f * (float)i;
    jaxauv_command_pack(&c, p);
    frame(JAXAUV_MSG_COMMAND_ID, JAXAUV_MSG_COMMAND_LEN, JAXAUV_MSG_COMMAND_CRC_EXTRA, c.seq, p);
    jaxauv_sensors_t s = {0};
    s.seq = 7u; s.due_time_ms = 123456u; s.attitude_rad[1] = -0.5f; s.rates_radps[2] = 0.25f;
    s.accel_mps2[0] = 9.5f; s.imu_calibration = 0xFFu; s.imu_age_ms = 3u; s.range_mm[0] = 150u;
    s.range_mm[1] = JAXAUV_NO_ECHO; s.range_mm[2] = 2000u; s.surge_mps = 0.0625f; s.flags = 6u;
    jaxauv_sensors_pack(&s, p);
    frame(JAXAUV_MSG_SENSORS_ID, JAXAUV_MSG_SENSORS_LEN, JAXAUV_MSG_SENSORS_CRC_EXTRA, s.seq, p);
    jaxauv_sensors_t back;
    jaxauv_sensors_unpack(p, 7u, &back);
    int same = back.seq == 7u && back.due_time_ms == s.due_time_ms && back.attitude_rad[1] == s.attitude_rad[1]
        && back.range_mm[1] == JAXAUV_NO_ECHO && back.surge_mps == s.surge_mps && back.flags == s.flags;
    printf("%d %d\n", jaxauv_sensors_valid(&back), same);
    return 0;
}
"""


def test_generated_header_agrees_with_the_codec(tmp_path):
    """C built on the generated header frames COMMAND and SENSORS byte for byte as encode() does."""
    import shutil

    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler (cc or gcc) on PATH")
    src = tmp_path / "t.c"
    src.write_text(_C_PROGRAM)
    exe = tmp_path / "t"
    subprocess.run([cc, "-std=c11", "-Wall", "-Wextra", "-Werror", "-Wdouble-promotion", "-pedantic",
                    "-I", os.path.join(ROOT, "hardware", "firmware", "include"), str(src), "-o", str(exe)],
                   check=True, capture_output=True, timeout=60)
    lines = subprocess.run([str(exe)], check=True, capture_output=True, text=True, timeout=10).stdout.split()
    cmd = P.Command(seq=0x1234, armed=True, duty=tuple(0.125 * i for i in range(7)))
    sens = P.Sensors(seq=7, due_time_ms=123456, attitude_rad=(0.0, -0.5, 0.0), rates_radps=(0.0, 0.0, 0.25),
                     accel_mps2=(9.5, 0.0, 0.0), imu_calibration=0xFF, imu_age_ms=3, range_mm=(150, M.NO_ECHO, 2000),
                     surge_mps=0.0625, flags=6)
    assert lines[0] == cobs.decode(P.encode(cmd)[:-1]).hex()
    assert lines[1] == cobs.decode(P.encode(sens)[:-1]).hex()
    assert lines[2:] == ["1", "1"]

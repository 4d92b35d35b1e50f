"""The firmware: the C estimator and controller against the JAX ones (golden vectors), on the host and on
the Cortex-M3 under QEMU; the M3 image's size; processor in the loop against ``simulate``; the failsafe
under QEMU.  Each test skips, naming the tool, when the toolchain is missing."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
FW = ROOT / "hardware" / "firmware"
EXACT = {"XLA_FLAGS": "--xla_backend_optimization_level=0 --xla_cpu_max_isa=AVX"}  # jaxauv.hil.export_c.XLA_EXACT_FLAGS
GOLDEN_LINE = re.compile(r"golden: (\d+) ticks, (\d+) mismatches, max ULP (\d+)")


def need(*tools):
    missing = [t for t in tools if shutil.which(t) is None]
    if missing:
        pytest.skip(f"needs {', '.join(missing)} (not installed; .ci/run installs gcc-arm-none-eabi, "
                    f"libnewlib-arm-none-eabi, qemu-system-arm)")


def cli(*args, env=None, timeout=600):
    return subprocess.run([sys.executable, "-m", "jaxauv.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT), **(env or {})))


def make(*args, timeout=300):
    return subprocess.run(["make", "-s", "-C", str(FW), *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="session")
def build_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("fwbuild")


ALT_OPTIONS = {  # every option the default scenario does not use
    'estimator = "kalman"': 'estimator = "raw"\nsonar_period_s = 0.2\nattitude_filter = false',
    'mixer = "desaturate"': 'mixer = "clip"\nform = "ideal"\nanti_windup = false',
    'actuation = "thrust"': 'actuation = "flow"',
    "derivative_on_measurement = true": "derivative_on_measurement = false",
}


#: the alt scenario's command low-pass when the default has none: nonzero, a different tau per axis [s]
ALT_COMMAND_TAU = (0.1, 0.25, 0.4, 0.15, 0.3)


def _toggle_command_filter(src: str) -> str:
    """The scenario text with the command low-pass switched: added when absent, removed when present."""
    if re.search(r"^command_filter_s\s*=", src, re.M):
        return re.sub(r"^command_filter_s\s*=.*$", "", src, flags=re.M)
    return src.replace('logic = "hard"', f'logic = "hard"\ncommand_filter_s = {list(ALT_COMMAND_TAU)}')


#: the rate-on runs: every axis with a measured rate, and a mix with heave left on the differenced estimate
RATE_RUNS = {"rate": "true", "rate3": '["sway", "pitch", "yaw"]'}


@pytest.fixture(scope="session")
def goldens(tmp_path_factory):
    """Four export-c runs side by side: the default scenario and gains, and the same
    scenario with every other controller and estimator option (the command low-pass switched too:
    on where the default has none, off where it has one); and the default with the derivative from
    the measured rate (RATE_RUNS); 2000 ticks each.  The recommended
    gains are tuned for the default options: with the others the vehicle drifts to the wall after
    about 45 s, which leaves the rest of that run to the lost-fix paths."""
    out = tmp_path_factory.mktemp("golden")
    src = (resources.files("jaxauv") / "data" / "table4_set1.toml").read_text()
    for a, b in ALT_OPTIONS.items():
        assert a in src
        src = src.replace(a, b)
    src = _toggle_command_filter(src)
    (out / "alt.toml").write_text(src)
    base = (resources.files("jaxauv") / "data" / "table4_set1.toml").read_text()
    for k, axes in RATE_RUNS.items():
        (out / f"{k}.toml").write_text(base.replace('logic = "hard"', f'logic = "hard"\nderivative_from_rate = {axes}'))
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["PYTHONPATH"] = str(ROOT)
    jobs = {"default": [], "alt": ["--scenario", str(out / "alt.toml")]}
    jobs.update({k: ["--scenario", str(out / f"{k}.toml")] for k in RATE_RUNS})
    # the alt run without the flags: export-c must set them itself (in a fresh interpreter)
    envs = {k: env if k == "alt" else dict(env, **EXACT) for k in jobs}
    # all four at once: the two cores stay busy until the last (each run is mostly its compile)
    procs = {k: subprocess.Popen([sys.executable, "-m", "jaxauv.cli", "export-c", *extra, "--out", str(out / k)],
                                 cwd=ROOT, env=envs[k], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for k, extra in jobs.items()}
    for k, p in procs.items():
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err
    for k in jobs:
        assert json.loads((out / k / "golden.json").read_text())["xla_flags"].split() == EXACT["XLA_FLAGS"].split()
    return {k: out / k for k in jobs}


@pytest.fixture(scope="session")
def golden(goldens):
    return goldens["default"]


def _golden_result(text):
    m = GOLDEN_LINE.search(text)
    assert m, text
    return tuple(int(x) for x in m.groups())


# ------------------------------------------------------------------------------ Python side, no tools

def test_golden_layout_is_the_c_header():
    """tests and C read the same file: the C structs list the Python fields in order, with their types."""
    from jaxauv.hil.export_c import HEADER, RECORD, XLA_EXACT_FLAGS

    assert EXACT["XLA_FLAGS"].split() == list(XLA_EXACT_FLAGS)
    text = (FW / "test" / "golden.h").read_text()
    ctype = {"f": "float", "u": "uint32_t", "i": "int32_t"}
    for name, fields in (("golden_header_t", HEADER), ("golden_record_t", RECORD)):
        body = re.search(r"typedef struct \{([^}]*)\} " + name, text).group(1)
        got = re.findall(r"(\w+) (\w+)(?:\[(\d+)\])?;", body)
        assert got == [(ctype[k], n, str(c) if c > 1 else "") for n, c, k in fields]


def test_pid_outputs_recover_the_filtered_pid_output():
    """The coverage check's inverse of the command low-pass: float32 filtered commands of known PID outputs
    give those outputs back to a few float32 roundings over a (and the commands themselves without it)."""
    from jaxauv.hil.export_c import pid_outputs

    rng = np.random.default_rng(3)
    u = np.clip(rng.normal(0.0, 1.0, (300, 5)), -1, 1).astype(np.float32)
    tau = np.float32([0.1, 0.25, 0.0, 2.0, 60.0])
    period = np.float32(0.1)
    a = period / (tau + period)
    c, prev = np.empty_like(u), np.float32([0.5, -0.5, 0.0, 0.25, 1.0])
    for k in range(len(u)):
        prev = c[k] = a * u[k] + (np.float32(1) - a) * prev
    h = {"command_filter": 1, "command_tau": tau, "period": period,
         "ctl0_command": np.float32([0.5, -0.5, 0.0, 0.25, 1.0])}
    err = np.abs(pid_outputs(h, c) - u)
    assert np.all(err <= 2 * np.finfo(np.float32).eps / a) and err[:, 2].max() == 0
    assert np.array_equal(pid_outputs(dict(h, command_filter=0), c), c)


def test_export_c_refuses_what_the_firmware_lacks(tmp_path, monkeypatch, capsys):
    from jaxauv.cli import main

    monkeypatch.setenv("XLA_FLAGS", EXACT["XLA_FLAGS"])  # no fresh interpreter: it fails before computing
    src = (resources.files("jaxauv") / "data" / "table4_set1.toml").read_text()
    bad = tmp_path / "smooth.toml"
    bad.write_text(src.replace('logic = "hard"', 'logic = "smooth"'))
    assert main(["export-c", "--scenario", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "smooth.toml" in err and "logic" in err and len(err.strip().splitlines()) == 1
    assert main(["export-c", "--ticks", "10", "--out", str(tmp_path / "o")]) == 2
    assert "--ticks" in capsys.readouterr().err
    # what still cannot run: a sway rate without the Kalman velocity (the raw fix has no rate)
    rated = tmp_path / "rated.toml"
    rated.write_text(src.replace('logic = "hard"', 'logic = "hard"\nderivative_from_rate = ["sway"]')
                     .replace('estimator = "kalman"', 'estimator = "raw"'))
    assert main(["export-c", "--scenario", str(rated), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "rated.toml" in err and "derivative_from_rate" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_golden_run_reaches_every_branch(golden):
    """The vectors exercise saturation, the yaw wrap, lost fixes and non-finite inputs (else 0 mismatches says little)."""
    from jaxauv.hil.export_c import HEADER, RECORD, _dtype, pid_outputs

    s = json.loads((golden / "golden.json").read_text())
    assert s["ticks"] >= 2000 and s["xla_flags"]
    blob = (golden / "golden.bin").read_bytes()
    hd = _dtype(HEADER)
    h = np.frombuffer(blob[:hd.itemsize], hd)[0]
    rec = np.frombuffer(blob[hd.itemsize:], _dtype(RECORD))
    assert len(rec) == s["ticks"]
    cmd, integ = rec["ctl_command"], rec["ctl_integrator"]
    # the PID outputs at their limit (with a command low-pass its output only nears it: the PID's
    # output is recovered from the recorded commands)
    saturated = np.abs(pid_outputs(h, cmd)) >= 1.0 - 1e-4
    assert s["saturated_ticks"] == int(np.sum(saturated.any(axis=1))) > 100
    assert saturated.sum() > 500
    # anti-windup: on some saturated ticks an integrator with a non-zero gain is frozen
    frozen = saturated[1:] & (np.diff(integ, axis=0) == 0) & (np.arange(5) != 2)
    assert frozen.sum() > 20
    assert s["yaw_wrap_crossings"] >= 4 and s["fix_invalid_ticks"] > 100
    assert s["faults"] == s["nonfinite_controller_inputs"] > 10
    assert not np.all(np.isfinite(rec["raw_ranges"])) and np.any(rec["raw_attitude"][:, 2] > np.pi)
    assert np.all(np.isfinite(rec["ctl_flows"])) and np.all(rec["ctl_flows"] >= 0)


def test_committed_gains_header_is_current(golden):
    """hardware/firmware/generated/jaxauv_gains.h is what export-c writes for the defaults (regenerate if not)."""
    committed = (FW / "generated" / "jaxauv_gains.h").read_text()
    assert committed == (golden / "jaxauv_gains.h").read_text(), \
        "stale: jaxauv export-c --out DIR, then copy DIR/jaxauv_gains.h to hardware/firmware/generated/"


# ------------------------------------------------------------------------------ host C

def test_c_units(build_dir):
    need("make", "cc")
    r = make(f"BUILD={build_dir}", "unit")
    assert r.returncode == 0, r.stdout + r.stderr
    assert re.search(r"unit: (\d+) checks, 0 failed", r.stdout)
    # the C encoder's frame decodes in the Python codec
    from jaxauv.hil import protocol as P

    frame = bytes.fromhex(re.search(r"frame:([0-9a-f]+)", r.stdout).group(1))
    dec = P.Decoder()
    (msg,) = dec.feed(frame)
    assert isinstance(msg, P.Actuators) and msg.seq == 77 and msg.armed and msg.faults == 3
    assert msg.duty == (0.0, 0.25, 0.5, 1.0, 0.0, 0.125, 0.75) and msg.measurement[4] == -3.0


def test_goldens_cover_the_command_filter_both_ways(goldens):
    """One golden run has the command low-pass (nonzero, a different tau per axis) and one has none, and
    the filter changed the recorded commands: the replays below prove it bit for bit both ways."""
    from jaxauv.hil.export_c import HEADER, RECORD, _dtype

    hd = _dtype(HEADER)
    runs = {}
    for k in ("default", "alt"):  # the rate runs have the default's (no) low-pass
        d = goldens[k]
        blob = (d / "golden.bin").read_bytes()
        h = np.frombuffer(blob[:hd.itemsize], hd)[0]
        tau = json.loads((d / "golden.json").read_text())["command_tau_s"]
        assert h["command_filter"][0] == (tau is not None)
        assert np.array_equal(h["command_tau"], np.zeros(5, np.float32) if tau is None else np.float32(tau))
        runs[k] = tau, np.frombuffer(blob[hd.itemsize:], _dtype(RECORD))["ctl_command"], h
    (tau, cmd, h), = [v for v in runs.values() if v[0] is not None]
    (_, raw, _), = [v for v in runs.values() if v[0] is None]
    assert min(tau) > 0
    if runs["alt"][0] is not None:  # the default has no filter: the alt run's differs per axis
        assert tau == [float(np.float32(t)) for t in ALT_COMMAND_TAU] and len(set(tau)) == 5
    # c[k] - c[k-1] = a (u[k] - c[k-1]) with |u|, |c| <= limit: no step beyond 2 a limit, a = Ts / (tau + Ts);
    # the saturated PID outputs of the unfiltered run swing further on every axis
    bound = 2 * h["output_limit"] * h["period"][0] / (np.float64(tau) + h["period"][0])
    steps = lambda c: np.max(np.abs(np.diff(c.astype(np.float64), axis=0)), axis=0)  # noqa: E731
    assert np.all(steps(cmd) <= bound * (1 + 1e-6)) and np.all(steps(raw) > 1.1 * bound), (steps(cmd), steps(raw))


@pytest.mark.parametrize("which", ["default", "alt", *RATE_RUNS])
def test_host_golden_bit_exact(goldens, build_dir, which):
    need("make", "cc")
    r = make(f"BUILD={build_dir}", "test-golden", f"GOLDEN={goldens[which]}")
    print(which, r.stdout)
    assert _golden_result(r.stdout) == (2000, 0, 0), r.stdout + r.stderr
    assert r.returncode == 0


def test_host_golden_sees_a_one_ulp_change(golden, build_dir, tmp_path):
    """The replay is not blind: one flow of one tick moved by one ULP is a mismatch of 1 ULP."""
    need("make", "cc")
    from jaxauv.hil.export_c import HEADER, RECORD, _dtype

    blob = bytearray((golden / "golden.bin").read_bytes())
    hd, rd = _dtype(HEADER), _dtype(RECORD)
    flows = np.frombuffer(bytes(blob[hd.itemsize:]), rd)["ctl_flows"]
    k, j = np.argwhere(flows[1000:] > 0)[0] + (1000, 0)
    off = hd.itemsize + k * rd.itemsize + rd.fields["ctl_flows"][1] + 4 * j
    v = np.frombuffer(bytes(blob[off:off + 4]), "<f4")[0]
    assert v == flows[k, j] > 0
    blob[off:off + 4] = np.nextafter(v, np.float32(1.0)).astype("<f4").tobytes()
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "golden.bin").write_bytes(bytes(blob))
    r = make(f"BUILD={build_dir}", "test-golden", f"GOLDEN={bad}")
    assert r.returncode != 0 and _golden_result(r.stdout) == (2000, 1, 1)


def _golden(d):
    from jaxauv.hil.export_c import HEADER, RECORD, _dtype

    blob = (d / "golden.bin").read_bytes()
    hd = _dtype(HEADER)
    return np.frombuffer(blob[:hd.itemsize], hd)[0], np.frombuffer(blob[hd.itemsize:], _dtype(RECORD))


def test_rate_goldens_reach_the_rate_paths(goldens):
    """The rate runs carry their axes, feed the controller the estimator's rates (with NaN and inf injected,
    which hold the axis and count a fault), and their recorded filter states are the filtered rates: a
    float32 numpy recursion of x_f[k+1] = x_f[k] + (N Ts) (-rate - x_f[k]) reproduces them to the bit."""
    want = {"rate": [0, 1, 1, 1, 1], "rate3": [0, 1, 0, 1, 1], "default": [0] * 5}
    for k, mask in want.items():
        h, rec = _golden(goldens[k])
        assert list(h["rate_axes"]) == mask
        s = json.loads((goldens[k] / "golden.json").read_text())
        assert s["faults"] == s["nonfinite_controller_inputs"]
        if k == "default":
            continue
        axes = np.flatnonzero(mask)
        assert s["nonfinite_rate_ticks"] >= 20 and s["faults"] > 10 + s["nonfinite_rate_ticks"] // 2
        # the controller's rates are the estimator's where nothing was injected
        rate, est = rec["ctl_rate"][:, axes], rec["est_rate"][:, axes]
        clean = np.isfinite(rate)
        assert np.array_equal(rate[clean], est[clean]) and np.all(np.isfinite(est))
        nts = np.float32(h["N"][axes] * h["period"][0])
        prev = np.float32(h["ctl0_filter"][axes])
        assert np.all(prev == 0)  # a filtered rate starts at rest
        err = rec["ctl_setpoint"][:, axes] - rec["ctl_measurement"][:, axes]
        ok = clean & np.isfinite(err)
        held = 0
        for t in range(len(rec)):
            d_in = np.where(ok[t], -rate[t], np.float32(0)).astype(np.float32)
            x = np.where(ok[t], prev + nts * (d_in - prev), prev).astype(np.float32)  # held: kept
            assert np.array_equal(x, rec["ctl_filter"][t, axes]), (k, t)
            held += int((~ok[t]).sum())
            prev = rec["ctl_filter"][t, axes]
        assert held >= s["nonfinite_rate_ticks"]
        # the pitch and yaw rates are the gyro's Euler rates at the estimated attitude (to float32 rounding:
        # numpy's trigonometry, not the project's sincos)
        phi, theta = rec["est_attitude"][:, 0].astype(np.float64), rec["est_attitude"][:, 1].astype(np.float64)
        q, r = rec["raw_rates"][:, 1].astype(np.float64), rec["raw_rates"][:, 2].astype(np.float64)
        assert np.allclose(rec["est_rate"][:, 3], q * np.cos(phi) - r * np.sin(phi), rtol=0, atol=1e-6)
        assert np.allclose(rec["est_rate"][:, 4], (q * np.sin(phi) + r * np.cos(phi)) / np.cos(theta), rtol=0, atol=1e-6)
        assert np.ptp(rec["est_rate"][:, 4]) > 0.05  # the vehicle turned: real rates, not zeros


def test_host_golden_needs_the_rate_path(goldens, build_dir, tmp_path):
    """The rate replay is not blind: the rate run replayed with pitch's flag cleared (the C then takes pitch's
    derivative from the differenced estimate) mismatches, and one estimator yaw rate moved by one ULP is one
    mismatch of 1 ULP."""
    need("make", "cc")
    from jaxauv.hil.export_c import HEADER, RECORD, _dtype

    hd, rd = _dtype(HEADER), _dtype(RECORD)
    blob = (goldens["rate"] / "golden.bin").read_bytes()
    off = hd.fields["rate_axes"][1] + 4 * 3
    assert np.frombuffer(blob[off:off + 4], "<u4")[0] == 1
    bad = tmp_path / "flag"
    bad.mkdir()
    (bad / "golden.bin").write_bytes(blob[:off] + b"\0\0\0\0" + blob[off + 4:])
    r = make(f"BUILD={build_dir}", "test-golden", f"GOLDEN={bad}")
    ticks, mismatches, _ = _golden_result(r.stdout)
    assert r.returncode != 0 and mismatches > 1000, r.stdout
    k = 1000
    off = hd.itemsize + k * rd.itemsize + rd.fields["est_rate"][1] + 4 * 4
    v = np.frombuffer(blob[off:off + 4], "<f4")[0]
    assert v == _golden(goldens["rate"])[1]["est_rate"][k, 4] and np.isfinite(v)
    one = tmp_path / "ulp"
    one.mkdir()
    (one / "golden.bin").write_bytes(blob[:off] + np.nextafter(v, np.float32(np.inf)).astype("<f4").tobytes()
                                     + blob[off + 4:])
    r = make(f"BUILD={build_dir}", "test-golden", f"GOLDEN={one}")
    assert r.returncode != 0 and _golden_result(r.stdout) == (2000, 1, 1), r.stdout


# ------------------------------------------------------------------------------ Cortex-M3

def test_m3_image_fits(build_dir):
    need("make", "arm-none-eabi-gcc")
    r = make(f"BUILD={build_dir}", "m3")
    assert r.returncode == 0, r.stdout + r.stderr
    text, data, bss = (int(x) for x in r.stdout.strip().splitlines()[-1].split()[:3])
    print(f"m3 image: text {text} B, data {data} B, bss {bss} B")
    assert text + data <= 64 * 1024  # flash target
    assert data + bss <= 96 * 1024   # the Due's SRAM
    assert text > 4000  # the core is in it, not stubbed out


@pytest.mark.parametrize("which", ["default", "alt", *RATE_RUNS])
def test_m3_golden_under_qemu(goldens, build_dir, which):
    """The golden vectors on the M3 build with the step's code in SRAM (M3_RAMFUNC=1: .ramfunc copied at
    reset and reached through the linker's long-branch veneers), the layout the Due build always has."""
    need("make", "arm-none-eabi-gcc", "arm-none-eabi-nm", "qemu-system-arm")
    r = make(f"BUILD={build_dir}", "M3_RAMFUNC=1", "m3-golden", f"GOLDEN={goldens[which]}")
    print(which, r.stdout)
    syms = subprocess.run(["arm-none-eabi-nm", str(build_dir / "m3" / "golden.elf")], capture_output=True,
                          text=True, check=True).stdout
    addr = {name: int(a, 16) for a, _, name in (line.split() for line in syms.splitlines() if line.count(" ") == 2)}
    for f in ("est_step", "controller_step", "pid_step", "fw_sqrtf"):
        assert 0x20000000 <= addr[f] < 0x20400000, f  # in the data SRAM, not the code memory at 0
    assert addr["golden_main"] < 0x20000000
    assert _golden_result(r.stdout) == (2000, 0, 0), r.stdout + r.stderr


@pytest.mark.parametrize("which", ["default", "rate"])
def test_m3_instructions_per_step(goldens, build_dir, which):
    """Instructions per estimator + controller step on the M3 (QEMU -icount, deterministic): the stages
    partition the step, fw_sqrtf beats newlib's, and regression bounds just above the measured figures
    (16.2k mean, 18.1k worst at -O3; 16.78k and 18.84k with a command low-pass of 0.3 s; 16.6k and 18.4k
    with the derivative from the rate on all four axes): the mean within the target's 16.8k (200 us at
    84 MHz, one instruction a cycle), the worst step not."""
    need("make", "arm-none-eabi-gcc", "qemu-system-arm")
    golden = goldens[which]
    r = make(f"BUILD={build_dir}", "m3-bench", f"GOLDEN={golden}")
    m = re.search(r"estimator (\d+)/(\d+), controller (\d+)/(\d+), both (\d+)/(\d+)", r.stdout)
    assert m, r.stdout + r.stderr
    est, _, ctl, _, both, worst = (int(x) for x in m.groups())
    print(r.stdout.strip(), f"-> {both / 84:.0f} us at 84 MHz and 1 cycle per instruction")
    stages = {k: int(v) for k, v in re.findall(r"bench: stage (.+?): (\d+) instructions per step", r.stdout)}
    assert len(stages) == 10 and min(stages.values()) > 0
    est_stages = sum(v for k, v in stages.items() if k.startswith("estimator"))
    # each printed mean is floored from the same SysTick counts that make the totals
    assert abs(est_stages - est) <= 6 and abs(sum(stages.values()) - both) <= 10
    assert abs(both - est - ctl) <= 2
    calls = dict(re.findall(r"(fw_sqrtf|newlib sqrtf|sincos|fmul) (\d+)", r.stdout))
    assert 0 < 3 * int(calls["fw_sqrtf"]) < int(calls["newlib sqrtf"])
    proto = [int(x) for x in re.search(r"SENSORS encode (\d+), decode (\d+); COMMAND encode (\d+), decode (\d+)",
                                       r.stdout).groups()]
    assert all(200 < x < 4000 for x in proto)
    assert both <= 16800  # the target, 200 us at 84 MHz
    # a regression bound (measured 18.12k; with a command low-pass 18.6-18.84k: its three float
    # operations per axis on the worst step's unsaturated axes)
    filtered = json.loads((golden / "golden.json").read_text())["command_tau_s"] is not None
    # the rate run: the estimator's Euler rates (4 products, 2 sums, a division: ~400) less the yaw wrap
    # the rate axis skips (~330 per step)
    assert worst <= (19000 if filtered else 18600 if which == "rate" else 18300)
    # the worst step's own stages, from the same SysTick counts, partition it exactly
    w = re.search(r"bench: worst step, tick (\d+):((?: \d+){10})", r.stdout)
    assert w and sum(int(x) for x in w.group(2).split()) == worst
    if which == "rate":
        # the option's cost on the same inputs: the same vectors with every rate flag cleared
        from jaxauv.hil.export_c import HEADER, _dtype

        blob = bytearray((golden / "golden.bin").read_bytes())
        off = _dtype(HEADER).fields["rate_axes"][1]
        blob[off:off + 20] = bytes(20)
        off_dir = build_dir / "rate-off"
        off_dir.mkdir(exist_ok=True)
        (off_dir / "golden.bin").write_bytes(bytes(blob))
        r0 = make(f"BUILD={build_dir}", "m3-bench", f"GOLDEN={off_dir}")
        m0 = re.search(r"estimator (\d+)/(\d+), controller (\d+)/(\d+), both (\d+)/(\d+)", r0.stdout)
        est0, _, ctl0, _, both0, worst0 = (int(x) for x in m0.groups())
        print(f"rate off on the same inputs: estimator {est0}, controller {ctl0}, both {both0}/{worst0}; "
              f"on: {est}, {ctl}, {both}/{worst}")
        # the estimator's Euler rates: 4 products, 2 sums and a division (~400); the controller's rate
        # axes skip the yaw wrap and form D x_f[k+1] instead of (D N) diff: no dearer
        assert 300 <= est - est0 <= 500 and ctl <= ctl0 and both - both0 <= 500


def test_m3_link_and_gains_under_qemu(tmp_path, build_dir):
    """The board image over its UART: boot state, gains read back and set (CRC as the Python codec
    computes it), refused while armed or unstable, saved only with the right CRC; bad frames counted."""
    need("make", "arm-none-eabi-gcc", "qemu-system-arm")
    from jaxauv import io
    from jaxauv.hil import messages as M, protocol as P
    from jaxauv.hil.messages import CAUSE, GAIN_OPTIONS, MODE, NAK_REASON, STATE, PROTOCOL_VERSION
    from jaxauv.hil.models import gains_message, options_bits
    from jaxauv.hil.pil import Link, Qemu

    # the committed gains header's image, shared with the size and deploy tests (jaxauv pil builds its own)
    r = make(f"BUILD={build_dir}", "m3")
    assert r.returncode == 0, r.stdout + r.stderr
    elf = str(build_dir / "m3" / "jaxauv_mps2.elf")
    with Qemu(elf, str(tmp_path)) as q:
        link = Link(q.sock)
        boot = link.wait(lambda m: isinstance(m, P.Status), timeout=20)
        assert (boot.state, boot.cause, boot.protocol_version) == (STATE["disarmed"], CAUSE["boot"], PROTOCOL_VERSION)
        link.send(P.GainsGet(seq=1))
        ack = link.wait(lambda m: isinstance(m, P.GainsAck))
        rec = json.loads((resources.files("jaxauv") / "data" / "recommended_gains.json").read_text())
        assert ack.P == tuple(float(np.float32(rec[a]["P"])) for a in ("surge", "sway", "heave", "pitch", "yaw"))
        fields = {f.name: getattr(ack, f.name) for f in M.BY_NAME["GAINS_SET"].fields}
        assert ack.crc == P.gains_crc(P.GainsSet(seq=0, **fields)) == boot.gains_crc and not ack.saved
        _, scenario = io.load_scenario(resources.files("jaxauv") / "data" / "table4_set1.toml")
        assert ack.command_tau_s == gains_message(io.recommended_gains(), scenario).command_tau_s
        new = P.GainsSet(seq=2, **dict(fields, P=(1.0, 2.0, 3.0, 4.0, 5.0)))
        link.send(new)
        ack = link.wait(lambda m: isinstance(m, P.GainsAck))
        assert ack.P == (1.0, 2.0, 3.0, 4.0, 5.0) and ack.crc == P.gains_crc(new) and not ack.saved
        link.send(P.GainsSet(seq=3, **dict(fields, N=(30.0,) * 5)))  # N Ts = 3: unstable filter
        nak = link.wait(lambda m: isinstance(m, P.Nak))
        assert (nak.refused_seq, nak.reason) == (3, NAK_REASON["invalid_value"])
        # the command low-pass: time constants without its option bit are refused (one "no filter" encoding)
        bit = GAIN_OPTIONS["command_filter"]
        link.send(P.GainsSet(seq=10, **dict(fields, options=fields["options"] & ~bit, command_tau_s=(0.2,) * 5)))
        assert link.wait(lambda m: isinstance(m, P.Nak)).refused_seq == 10
        filt = P.GainsSet(seq=11, **dict(fields, options=fields["options"] | bit, command_tau_s=(0.1, 0.2, 0.0, 0.4, 60.0)))
        link.send(filt)
        back = link.wait(lambda m: isinstance(m, P.GainsAck))
        assert back.command_tau_s == filt.command_tau_s and back.options & bit and back.crc == P.gains_crc(filt)
        # the rate axes (protocol 3): surge's bit and a rate without derivative on measurement are refused;
        # all four with it come back in GAINS_ACK, in the CRC
        from jaxauv.hil.messages import RATE_AXES

        dom = GAIN_OPTIONS["derivative_on_measurement"]
        for seq, bad in ((12, dict(fields, rate_axes=1)), (13, dict(fields, rate_axes=8, options=fields["options"] & ~dom))):
            link.send(P.GainsSet(seq=seq, **bad))
            nak = link.wait(lambda m: isinstance(m, P.Nak))
            assert (nak.refused_seq, nak.reason) == (seq, NAK_REASON["invalid_value"])
        rated = P.GainsSet(seq=14, **dict(fields, rate_axes=sum(RATE_AXES.values())))
        link.send(rated)
        back = link.wait(lambda m: isinstance(m, P.GainsAck))
        assert back.rate_axes == 30 and back.crc == P.gains_crc(rated) != P.gains_crc(new)
        link.send(new)
        ack = link.wait(lambda m: isinstance(m, P.GainsAck))
        assert ack.crc == P.gains_crc(new) and ack.rate_axes == 0
        link.send(P.GainsSave(seq=4, crc=(ack.crc + 1) & 0xFFFF))
        assert link.wait(lambda m: isinstance(m, P.Nak)).reason == NAK_REASON["crc_mismatch"]
        link.send(P.GainsSave(seq=5, crc=ack.crc))
        saved = link.wait(lambda m: isinstance(m, P.GainsAck))
        assert saved.saved and saved.crc == ack.crc
        link.send(P.Arm(seq=6, mode=MODE["onboard"]))
        assert link.wait(lambda m: isinstance(m, P.Status)).state == STATE["armed"]
        link.send(new)
        assert link.wait(lambda m: isinstance(m, P.Nak)).reason == NAK_REASON["wrong_state"]
        frame = bytearray(P.encode(P.GainsGet(seq=7)))
        frame[2] ^= 0x10  # a flipped bit
        q.sock.sendall(bytes(frame) + P.encode(P.GainsGet(seq=8), version=PROTOCOL_VERSION + 1))
        link.send(P.GainsGet(seq=9))
        status = link.wait(lambda m: isinstance(m, P.Status) and m.accepted >= 8)
        assert status.rejected == 2 and status.state == STATE["armed"]
        # the default scenario's options: anti-windup, derivative on measurement, desaturate, thrust, parallel,
        # and the command low-pass when the built-in scenario sets one
        assert fields["options"] == sum(GAIN_OPTIONS.values()) - (0 if scenario.command_filter is not None else bit)
        assert fields["options"] == options_bits(scenario)


def test_deploy_to_the_m3_firmware(tmp_path, build_dir):
    """The host's `jaxauv deploy` against the firmware itself (QEMU, UART on a TCP socket): upload,
    read back, compare the CRC, save."""
    need("make", "arm-none-eabi-gcc", "qemu-system-arm")
    import socket

    r = make(f"BUILD={build_dir}", "m3")
    assert r.returncode == 0, r.stderr
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = ["qemu-system-arm", "-M", "mps2-an385", "-display", "none", "-monitor", "none",
           "-serial", f"tcp:127.0.0.1:{port},server=on,wait=off", "-kernel", str(build_dir / "m3" / "jaxauv_mps2.elf")]
    if shutil.which("setpriv"):
        cmd = ["setpriv", "--pdeathsig", "KILL", *cmd]
    qemu = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        gains = str(resources.files("jaxauv") / "data" / "paper_gains.json")
        out = None
        for _ in range(50):  # the socket opens a moment after QEMU starts
            out = cli("deploy", gains, "--port", f"socket://127.0.0.1:{port}", "--save", timeout=120)
            if out.returncode == 0 or "refused" not in (out.stderr + out.stdout).lower():
                break
        assert out.returncode == 0, out.stdout + out.stderr
        assert "read back and matching" in out.stdout and "saved to flash" in out.stdout
    finally:
        qemu.kill()
        qemu.wait(timeout=30)


# ------------------------------------------------------------------------------ processor in the loop

@pytest.fixture(scope="session")
def pil_run(tmp_path_factory):
    """30 s of the default scenario with the firmware in the loop, then the failsafe check; and simulate."""
    need("make", "arm-none-eabi-gcc", "qemu-system-arm")
    out = tmp_path_factory.mktemp("pil")
    scen = out / "s30.toml"
    src = (resources.files("jaxauv") / "data" / "table4_set1.toml").read_text()
    scen.write_text(src.replace("duration_s = 60.0", "duration_s = 30.0"))
    env = dict(os.environ, PYTHONPATH=str(ROOT), **EXACT)
    runs = [subprocess.Popen([sys.executable, "-m", "jaxauv.cli", *args], cwd=ROOT, env=env, text=True,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
            for args in (("pil", "--duration", "30", "--failsafe", "--out", str(out / "pil")),
                         ("simulate", "--scenario", str(scen), "--out", str(out / "sim")))]
    try:
        for p in runs:  # side by side: the two cores
            _, err = p.communicate(timeout=600)
            assert p.returncode == 0, err[-3000:]
    finally:
        for p in runs:  # the pil run owns a QEMU: never leave it behind
            if p.poll() is None:
                p.kill()
                p.wait(timeout=30)
    return out


def test_pil_equals_simulate(pil_run):
    from jaxauv import io

    pil = io.read_trajectory_csv(pil_run / "pil" / "trajectory.csv")
    sim = io.read_trajectory_csv(pil_run / "sim" / "trajectory.csv")
    assert len(pil["t_s"]) == len(sim["t_s"]) == 300
    dpos = max(np.max(np.abs(pil[c] - sim[c])) for c in ("x_m", "y_m", "z_m"))
    dang = max(np.max(np.abs(pil[c] - sim[c])) for c in ("roll_deg", "pitch_deg", "yaw_deg"))
    stats = json.loads((pil_run / "pil" / "pil.json").read_text())
    print(f"pil vs simulate over 30 s: {dpos:.3g} m, {dang:.3g} deg; {stats}")
    assert dpos <= 1e-4 and dang <= 1e-3
    assert np.ptp(sim["y_m"]) > 0.05  # the vehicle moved: the comparison is of a real manoeuvre
    assert stats["firmware_vs_jax_measurement_max_abs"] == 0.0  # onboard estimate: the JAX one, to the bit
    # every duty the firmware sent is JAX's flow / Q_max to the bit, so the plant ran on JAX's flows
    assert stats["firmware_vs_jax_duty_mismatches"] == 0 and stats["firmware_vs_jax_flow_max_abs_m3ps"] == 0.0
    pm = json.loads((pil_run / "pil" / "metrics.json").read_text())
    sm = json.loads((pil_run / "sim" / "metrics.json").read_text())
    for axis in ("sway", "heave", "pitch", "yaw"):
        for k in ("rise_time_s", "overshoot_pct"):
            if sm[axis] and sm[axis][k] is not None:
                assert pm[axis][k] == pytest.approx(sm[axis][k], rel=1e-3, abs=1e-3)


def test_failsafe_under_qemu(pil_run):
    """Stream stopped: pumps off within 300 ms of the firmware's clock, latched until ARM."""
    fs = json.loads((pil_run / "pil" / "pil.json").read_text())["failsafe"]
    print(fs)
    assert fs["tripped"] and fs["latency_ms"] <= 300
    assert fs["latency_ms"] >= 250  # it waits the timeout out: no trip on a live stream
    assert fs["pumps_off_after_trip"] and fs["latched_with_stream_back"] and fs["rearmed_by_arm"]

"""Jet geometry, the derived switching table (Table III) and the logic/mixer."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxauv
from jaxauv.jets import ROWS, TABLE_III_ROWS, allocation_matrix, axis_flows_squared, derive_switching_table, mix, thrust

# Paper Table III as printed, all 12 rows in its order (the roll rows +K, -K are all zero).
PAPER_TABLE_III = {
    "+X": [0, 0, 0, 0, 0, 0, 1],
    "-X": [0, 0, 0, 0, 0, 0, 0],
    "+Y": [0.841, 0, 1, 0.841, 0, 1, 0],
    "-Y": [0.841, 1, 0, 0.841, 1, 0, 0],
    "+Z": [1, 0, 0, 1, 0, 0, 0],
    "-Z": [0, 1, 1, 0, 1, 1, 0],
    "+K": [0, 0, 0, 0, 0, 0, 0],
    "-K": [0, 0, 0, 0, 0, 0, 0],
    "+M": [0, 0.841, 0.841, 1, 0, 0, 0],
    "-M": [1, 0, 0, 0, 0.841, 0.841, 0],
    "+N": [0.841, 0, 1, 0.841, 1, 0, 0],
    "-N": [0.841, 1, 0, 0.841, 0, 1, 0],
}
# The stored (controlled-axes) table: Table III without the roll rows.
TABLE_III = np.array([PAPER_TABLE_III[r] for r in ROWS])
WRENCH = {"X": 0, "Y": 1, "Z": 2, "M": 4, "N": 5}


def test_table_iii_derived_from_geometry(vehicle64):
    table = np.asarray(vehicle64.switching_table)
    np.testing.assert_allclose(table, TABLE_III, atol=5e-4)  # Table III prints 3 decimals
    # the 0.841 entries are (1/sqrt 2)^(1/2): the flow ratio that cancels the 45 deg components
    assert table[2, 0] == pytest.approx(2 ** -0.25, abs=1e-7)


def test_allocation_matrix_columns_follow_eqs_1_to_5(vehicle64):
    B = np.asarray(allocation_matrix(vehicle64.jets))
    L = float(vehicle64.jets.lever)
    s = 1 / np.sqrt(2)
    # J3: fore, pushes +Y and -Z at 45 deg -> Y +s, Z -s, pitch +L s (Eq. 4), yaw +L s (Eq. 5)
    np.testing.assert_allclose(B[:, 2], [0, s, -s, 0, L * s, L * s], atol=1e-12)
    # J4: aft, +Z -> pitch moment +L (Eq. 4: +Q4^2)
    np.testing.assert_allclose(B[:, 3], [0, 0, 1, 0, L, 0], atol=1e-12)
    # J7: surge, no moment
    np.testing.assert_allclose(B[:, 6], [1, 0, 0, 0, 0, 0], atol=1e-12)
    # no jet makes a roll moment (Eq. 6 has no jet term)
    np.testing.assert_allclose(B[3], 0.0, atol=1e-15)


def test_twelve_row_table_in_the_papers_order(vehicle64):
    assert TABLE_III_ROWS == tuple(PAPER_TABLE_III)  # the paper's row order
    full = derive_switching_table(vehicle64.jets, float(vehicle64.pumps.max_flow), float(vehicle64.rho),
                                  rows=TABLE_III_ROWS)
    assert full.shape == (12, 7)
    np.testing.assert_allclose(full, np.array(list(PAPER_TABLE_III.values())), atol=5e-4)
    # the roll rows come out of the same programme (zero: every line of action crosses the x axis)
    assert np.all(full[[TABLE_III_ROWS.index("+K"), TABLE_III_ROWS.index("-K")]] == 0.0)
    # the controlled rows are the stored table, exactly
    np.testing.assert_array_equal(full[[TABLE_III_ROWS.index(r) for r in ROWS]],
                                  np.asarray(vehicle64.switching_table))


def test_cli_jets_prints_all_twelve_rows(capsys):
    from jaxauv import cli

    assert cli.main(["jets", "--json"]) == 0
    table = json.loads(capsys.readouterr().out)
    assert list(table) == list(PAPER_TABLE_III)  # all 12 keys, in the paper's order
    for row, values in PAPER_TABLE_III.items():
        assert table[row] == pytest.approx(values, abs=5e-4), row
    assert cli.main(["jets"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["row"] + [f"J{i}" for i in range(1, 8)]
    assert [ln.split()[0] for ln in lines[1:]] == list(PAPER_TABLE_III)
    for ln in lines[1:]:
        row, *values = ln.split()
        assert [float(x) for x in values] == pytest.approx(PAPER_TABLE_III[row], abs=5e-4), row


@pytest.mark.parametrize("row", [r for r in ROWS if r != "-X"])
def test_each_row_gives_a_single_axis_wrench(vehicle64, row):
    flows = vehicle64.pumps.max_flow * vehicle64.switching_table[ROWS.index(row)]
    tau = np.asarray(allocation_matrix(vehicle64.jets) @ thrust(vehicle64.jets, flows, vehicle64.rho))
    axis = WRENCH[row[1]]
    sign = 1.0 if row[0] == "+" else -1.0
    assert sign * tau[axis] > 0
    others = np.delete(tau, axis)
    assert np.max(np.abs(others)) < 1e-9 * abs(tau[axis])


def test_table_derivation_works_for_another_layout(x64):
    """Rotate the lateral jets to 30 deg off vertical: rows still give pure wrenches."""
    a = np.deg2rad(30.0)
    d = np.array(jaxauv.jets.PAPER_DIRECTIONS)
    for i, sy in ((1, -1), (2, 1), (4, -1), (5, 1)):
        d[i] = [0, sy * np.sin(a), -np.cos(a)]
    jets = jaxauv.Jets(directions=jnp.asarray(d), stations=jnp.asarray(jaxauv.jets.PAPER_STATIONS),
                       lever=jnp.asarray(0.3), area=jnp.full(7, 2e-5))
    table = derive_switching_table(jets, 3e-5, 1000.0)
    B = np.asarray(allocation_matrix(jets))
    for k, row in enumerate(ROWS):
        tau = B @ (1000.0 * (3e-5 * table[k]) ** 2 / 2e-5)
        if row == "-X":
            assert np.all(table[k] == 0)
            continue
        axis = WRENCH[row[1]]
        assert (1 if row[0] == "+" else -1) * tau[axis] > 0
        assert np.max(np.abs(np.delete(tau, axis))) < 1e-7 * abs(tau[axis])
    # +Z: J1 and J4 act alone along Z, as in the paper's layout
    np.testing.assert_allclose(table[ROWS.index("+Z")], [1, 0, 0, 1, 0, 0, 0], atol=1e-6)


@pytest.mark.parametrize("actuation", ["thrust", "flow"])
def test_single_axis_command_scales_its_row(vehicle64, actuation):
    qmax = vehicle64.pumps.max_flow
    for k, axis in enumerate(jaxauv.AXES):
        for c in (0.4, -0.7):
            cmd = jnp.zeros(5).at[k].set(c)
            q = mix(axis_flows_squared(vehicle64.switching_table, cmd, qmax, actuation=actuation), qmax)
            row = vehicle64.switching_table[2 * k + (0 if c > 0 else 1)]
            scale = np.sqrt(abs(c)) if actuation == "thrust" else abs(c)
            np.testing.assert_allclose(np.asarray(q), np.asarray(qmax * scale * row), rtol=1e-12, atol=1e-18)


def test_desaturate_keeps_wrench_direction(vehicle64):
    v = vehicle64
    qmax = v.pumps.max_flow
    cmd = jnp.array([0.0, 1.0, -1.0, 1.0, 1.0])  # Table IV set 1 at full demand: pumps oversubscribed
    sq = axis_flows_squared(v.switching_table, cmd, qmax)
    assert float(jnp.max(sq)) > float(qmax**2)  # the demand does saturate
    B = allocation_matrix(v.jets)
    demand = B @ (v.rho * sq / v.jets.area)
    q = mix(sq, qmax, mixer="desaturate")
    got = B @ thrust(v.jets, q, v.rho)
    assert float(jnp.max(q)) == pytest.approx(float(qmax), rel=1e-12)
    cos = float(got @ demand / (jnp.linalg.norm(got) * jnp.linalg.norm(demand)))
    assert cos == pytest.approx(1.0, abs=1e-12)
    clipped = B @ thrust(v.jets, mix(sq, qmax, mixer="clip"), v.rho)
    cos_clip = float(clipped @ demand / (jnp.linalg.norm(clipped) * jnp.linalg.norm(demand)))
    assert cos_clip < 0.999  # clipping turns the wrench; that is why desaturate exists


@pytest.mark.parametrize("mixer", ["clip", "desaturate"])
@pytest.mark.parametrize("actuation", ["thrust", "flow"])
def test_smooth_logic_converges_to_hard(vehicle64, mixer, actuation):
    rng = np.random.default_rng(0)
    cmds = rng.uniform(0.05, 1.0, size=(64, 5)) * rng.choice([-1.0, 1.0], size=(64, 5))
    qmax = vehicle64.pumps.max_flow
    table = vehicle64.switching_table

    def flows(logic, eps):
        def one(c):
            sq = axis_flows_squared(table, c, qmax, logic=logic, eps=eps, actuation=actuation)
            return mix(sq, qmax, mixer=mixer, logic=logic, eps=eps)
        return np.asarray(jax.vmap(one)(jnp.asarray(cmds)))

    hard = flows("hard", 0.0)
    errs = []
    for eps in (1e-1, 1e-2, 1e-3, 1e-4):
        smooth = flows("smooth", eps)
        errs.append(np.max(np.abs(smooth - hard)) / float(qmax))
    assert all(b < a for a, b in zip(errs, errs[1:])), errs
    assert errs[-1] < 1e-3

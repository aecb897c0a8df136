"""The NXT unit of an exported ``nxtway`` controller (``controller_nxt.c``,
imqelm_jax.export_nxt): compiled with the system C compiler, against its JAX twin
(imqelm_jax.nxt_io) on the same raw readings, and flying the simulated robot
(imqelm_jax.nxt_flight, envs.nxt_raw)."""

from __future__ import annotations

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import nxt_raw, twip
from imqelm_jax import cbuild, nxt_flight, nxt_footprint, nxt_io
from imqelm_jax import export as X
from imqelm_jax import numpy_controller as nc

pytestmark = pytest.mark.skipif(cbuild.compiler() is None, reason="no C compiler")
STEPS = 15000


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A controller trained on nxtway by the realistic preset's full protocol (15000 steps
    and one frozen test trial), 2 seeds (about 10 s), the first successful run exported."""
    from benchmarks import sweep

    out = tmp_path_factory.mktemp("sweep")
    rc = sweep.main(["--preset", "realistic", "--algos", "im-q-elm", "--seeds", "2",
                     "--quiet", "--out", str(out), "--no-figures", "--no-frozen-eval"])
    assert rc == 0
    exp = tmp_path_factory.mktemp("exp") / "ctl"
    assert X.main(["--from", str(out), "--out", str(exp)]) == 0
    return exp


@pytest.fixture(scope="module")
def unit(exported, tmp_path_factory):
    return nxt_flight.CUnit(nxt_flight.build_library(exported, tmp_path_factory.mktemp("lib")))


@pytest.fixture(scope="module")
def doc(exported):
    return json.loads((exported / "controller.json").read_text())


def test_files(exported, doc):
    names = sorted(p.name for p in exported.iterdir())
    assert names == ["controller.h", "controller.json", "controller.npz",
                     "controller_nxt.c", "controller_nxt.h"]
    assert doc["provenance"]["config"]["env"] == "nxtway" and doc["format_version"] == 3
    src = (exported / "controller_nxt.c").read_text()
    assert '#include "controller.h"' in src and "imqelm_force(obs)" in src
    assert "malloc" not in src


def _raw_sequence(unit, doc, steps):
    """Raw readings of closed-loop flights of the C unit from protocol initial states,
    one after the other until ``steps``."""
    sim = nxt_flight.Simulator(doc["env"])
    raws, i = [], 0
    while sum(len(r) for r in raws) < steps:
        k = jax.random.fold_in(jax.random.PRNGKey(7), i)
        y0 = sim.initial_state(jax.random.fold_in(k, 0))
        raws.append(nxt_flight.fly(unit, sim, y0, jax.random.fold_in(k, 1), steps).raw)
        i += 1
    return np.concatenate(raws)[:steps]


def test_c_equals_twin(unit, doc):
    """Fed the same 15000 raw readings (and predicting with the same commands), the C
    unit's observation equals the twin's to the bit, its duty before rounding equals the
    twin's duty of the same force, and its command the twin's command wherever the policy
    is not at a tie between two levels."""
    raw = _raw_sequence(unit, doc, STEPS)
    theta0, offset = 0.01, 601.0
    unit.init(theta0, offset)
    got = [unit.step(*map(int, r)) for r in raw]
    c_obs = np.asarray([s.obs for s in got])
    c_force = np.asarray([s.force for s in got], np.float32)
    c_duty_f = np.asarray([s.duty_f for s in got], np.float32)
    c_duty = np.asarray([s.duty for s in got], np.int32)

    p = nxt_io.params_from_env(doc["env"])
    r = jnp.asarray(raw)

    d = jnp.asarray(c_duty)

    @jax.jit
    def twin(raw, duty):
        def body(s, x):
            s, o = nxt_io.step(s, nxt_io.NXTRaw(x[0][0], x[0][1], x[0][2]), p)
            return nxt_io.command(s, x[1], x[0][3], p), o
        return jax.lax.scan(body, nxt_io.init(p, theta0, offset), (raw, duty))[1]

    obs = np.asarray(twin(r, d))
    # jitted, XLA's CPU compiler fuses multiply-adds (one rounding fewer); the observer is
    # stable, so those ulps stay ulps
    np.testing.assert_allclose(c_obs, obs, rtol=1e-4, atol=1e-5)
    s = nxt_io.init(p, theta0, offset)
    for t in range(300):  # op by op, each rounded as in C: to the bit
        s, o = nxt_io.step(s, nxt_io.NXTRaw(*r[t, :3]), p)
        np.testing.assert_array_equal(c_obs[t], np.asarray(o))
        s = nxt_io.command(s, d[t], r[t, 3], p)
    duty_f = np.asarray(jax.jit(jax.vmap(lambda f, mv: nxt_io.duty(f, mv, p)))(c_force, r[:, 3]))
    np.testing.assert_allclose(c_duty_f, duty_f, rtol=1e-6)
    np.testing.assert_array_equal(c_duty, np.asarray(jax.jit(nxt_io.round_duty)(c_duty_f)))

    ctl = nc.from_dict(doc)
    u = np.asarray([ctl.actor_level(o) for o in c_obs])
    gap = np.sort(np.abs(u[:, None] - ctl.force_levels[None, :]), axis=1)
    # a tie: u within float32 rounding (C's tanhf against NumPy's float64) of a midpoint
    ok = gap[:, 1] - gap[:, 0] > 1e-5
    assert ok.sum() >= STEPS - STEPS // 200
    py_force = np.asarray([ctl.force(o) for o in c_obs], np.float32)
    np.testing.assert_array_equal(c_force[ok], py_force[ok])
    twin_duty = np.asarray(jax.jit(lambda f, mv: nxt_io.round_duty(nxt_io.duty(f, mv, p)))(
        py_force, r[:, 3]))
    edge = np.abs(np.abs(c_duty_f) % 1 - 0.5) < 1e-3  # where a ulp could round the other way
    assert (ok & ~edge).sum() >= STEPS // 2  # the levels give duties at k * 2.5 at 8 V
    np.testing.assert_array_equal(c_duty[ok & ~edge], twin_duty[ok & ~edge])
    assert len(np.unique(c_duty)) >= 5 and np.abs(c_duty).max() <= 100


def test_rounding_and_saturation(unit, doc):
    p = nxt_io.params_from_env(doc["env"])._replace(volt_per_newton=0.42)
    d = np.asarray([0.5, -0.5, 1.5, -1.5, 2.4999998, -2.4999998, 99.5, 0.49999997, 0.0,
                    -0.0, 3.5000002], np.float32)
    want = np.asarray([1, -1, 2, -2, 2, -2, 100, 0, 0, 0, 4], np.int32)
    np.testing.assert_array_equal(np.asarray(jax.vmap(nxt_io.round_duty)(d)), want)
    np.testing.assert_array_equal([unit.lib.imqelm_nxt_round(float(v)) for v in d], want)
    assert float(nxt_io.duty(1e6, 8000, p)) == 100.0 and float(nxt_io.duty(-1e6, 8000, p)) == -100
    assert float(nxt_io.duty(jnp.nan, 8000, p)) == 0.0
    assert unit.lib.imqelm_nxt_duty(float("nan"), 8000) == 0.0
    assert unit.lib.imqelm_nxt_duty(1e6, 0) == 100.0


def test_duty_is_the_models_voltage(doc):
    """The unit's duty of a force, driven back through the motor model
    (envs.nxt_raw.drive_force), gives the force: the model's action is the stall force of
    the voltage; and the force limit is 100 % at the model's 8 V."""
    params = nxt_flight.robot_params(doc["env"])
    p = nxt_io.params_from_env(doc["env"])
    forces = jnp.linspace(-4.7, 4.7, 21)
    back = nxt_raw.drive_force(nxt_io.duty(forces, 7600, p), 7600, params)
    np.testing.assert_allclose(np.asarray(back), np.asarray(forces), rtol=1e-5, atol=1e-6)
    full = float(nxt_io.duty(params.max_force, 1000 * twip.motor_constants()["v_max"], p))
    assert abs(full - 100.0) < 1e-3
    # the observer predicts with the integer duty's force, the motor model's
    duties = jnp.arange(-100, 101, 7)
    mine = duties.astype(jnp.float32) * 7600 * nxt_io.newton_per_duty_mv(p)
    np.testing.assert_allclose(np.asarray(mine), np.asarray(nxt_raw.drive_force(
        duties, 7600, params)), rtol=1e-5, atol=1e-6)


def test_observer_design(doc, exported):
    """The observer's error dynamics ``(I - L C) A`` are stable on the model, and the C
    unit holds the gain the twin uses, to the float."""
    A4, B4, L = nxt_io.design_observer(doc["env"])
    A = np.eye(5)
    A[:4, :4] = A4
    R = float(doc["env"]["R"])
    C = np.array([[0, 1, 0, 0, 1], [-1, 0, 1 / R, 0, 0]], float)
    rho = np.abs(np.linalg.eigvals((np.eye(5) - L @ C) @ A)).max()
    assert rho < 0.999, rho
    # a steady-state gain corrects the gyro's rate mostly into theta_dot, its offset slowly
    assert 0.5 < L[1, 0] < 1.0 and 0 < abs(L[4, 0]) < 0.05
    src = (exported / "controller_nxt.c").read_text()
    p = nxt_io.params_from_env(doc["env"])
    for row in p.L:
        assert "{" + ", ".join(f"{v:.9e}f" for v in row) + "}" in src


def _flights(unit, doc, steps, starts=3, seed=0):
    sim = nxt_flight.Simulator(doc["env"])
    for i in range(starts):
        k = jax.random.fold_in(jax.random.PRNGKey(seed), i)
        y0 = sim.initial_state(jax.random.fold_in(k, 0))
        yield y0, sim, nxt_flight.fly(unit, sim, y0, jax.random.fold_in(k, 1), steps)


@pytest.fixture(scope="module")
def lqr_unit(tmp_path_factory):
    """The reference LQR (designed on nxtway's nominal linear model) as the unit's policy."""
    doc = nxt_flight.lqr_doc()
    folder = nxt_flight.write_lqr_unit(doc, tmp_path_factory.mktemp("lqr") / "unit")
    return nxt_flight.CUnit(nxt_flight.build_library(folder, folder)), doc


def test_closed_loop_flies(unit, doc):
    """The C unit with the learned controller flies the simulated nxtway from protocol
    initial states on the raw readings (gyro offset 601.3 counts, calibrated, battery
    8000 mV) for 10 s each (15000 steps: test_balances_15000, slow)."""
    for i, (_, _, f) in enumerate(_flights(unit, doc, 1000)):
        assert f.steps == 1000 and not f.fell, (i, f.steps)
        assert np.all(np.abs(f.duty) <= 100)


def test_observer_estimate(lqr_unit):
    """On closed-loop flights of the LQR through the C unit, after the first second (the
    initial rates are unknown to it) the observer's RMS errors are within a few times the
    sensors' own: tilt 4 mrad (the integrated gyro noise), tilt rate 0.04 rad/s (the gyro's
    0.02), travel 2 mm (R times the tilt's, plus the encoders' 1 degree, 0.7 mm) and speed
    6 mm/s (a window-differenced wheel speed's step is 17 mm/s), and the speed error is
    a quarter of the training env's reading's step."""
    unit, doc = lqr_unit
    for y0, sim, f in _flights(unit, doc, 1500):
        assert not f.fell
        true = f.states[:-1, :4].copy()
        true[:, 2] -= y0[2] - sim.params.R * y0[0]  # the unit's x is 0 at R theta0
        rms = np.sqrt(np.mean((f.obs - true)[100:].astype(np.float64) ** 2, axis=0))
        assert np.all(rms < [0.004, 0.04, 0.002, 0.006]), rms
        assert rms[3] < 0.25 * float(doc["env"]["R"] * doc["env"]["speed_res"]), rms


def test_lqr_balances(lqr_unit):
    """The LQR flown through the C unit balances 3000 steps from 3 protocol starts without
    the chatter of the window-differenced speed (RMS tilt rate 3.8 rad/s there)."""
    unit, doc = lqr_unit
    for i, (_, _, f) in enumerate(_flights(unit, doc, 3000)):
        assert f.steps == 3000 and not f.fell, (i, f.steps)
        assert f.rms_theta_dot < 0.2, (i, f.rms_theta_dot)


@pytest.mark.slow
def test_lqr_balances_15000(lqr_unit):
    """The LQR through the C unit balances the protocol's 15000 steps from 3 starts."""
    unit, doc = lqr_unit
    for i, (_, _, f) in enumerate(_flights(unit, doc, STEPS)):
        assert not f.fell and f.steps == STEPS, (i, f.steps)
        assert f.rms_theta_dot < 0.2, (i, f.rms_theta_dot)


@pytest.mark.slow
def test_balances_15000(unit, doc):
    """The learned controller through the C unit balances the protocol's 15000 steps from
    3 starts (the 40 ms window's estimate let it fall or leave the floor within 50 s)."""
    for i, (_, _, f) in enumerate(_flights(unit, doc, STEPS)):
        assert not f.fell and f.steps == STEPS, (i, f.steps)


def test_footprint(exported):
    fp = nxt_footprint.footprint(exported)
    host = fp["host"]
    assert host["state_bytes"] == 4 * (nxt_io.NZ + 1)
    assert 500 < host["flash_bytes"] < 20000 and host["stack_bytes"] > 0
    if shutil.which("g++"):
        s = fp["per_step"]
        n = json.loads((exported / "controller.json").read_text())["n_hidden"]
        assert s["math_calls"] >= n and s["div"] >= 4 * n and s["flops"] > 12 * n


def test_cli_flight(exported, capsys):
    assert nxt_flight.main(["--from", str(exported), "--trials", "1", "--steps", "200"]) == 0
    out = capsys.readouterr().out
    assert "C unit" in out and "1 of 1 flights balanced 200 steps" in out
    assert nxt_flight.main(["--from", str(exported), "--steps", "0"]) == 2
    assert "--steps is 0, expected 1 to 1000000" in capsys.readouterr().err
    assert nxt_flight.main(["--lqr", "--trials", "1", "--steps", "200", "--twin"]) == 0
    out = capsys.readouterr().out
    assert "JAX twin" in out and "the LQR" in out and "1 of 1 flights balanced" in out
    assert nxt_flight.main(["--steps", "200"]) == 2
    assert "--from is required" in capsys.readouterr().err

"""Controller export (imqelm_jax.export), its NumPy evaluator (imqelm_jax.numpy_controller)
and its C header, against the in-JAX greedy policy of the same trained weights."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imqelm_jax import agent, elm
from imqelm_jax import config as C
from imqelm_jax import export as X
from imqelm_jax import numpy_controller as nc

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory):
    """A real (tiny) sweep of im-q-discrete: 3 seeds, success at 80 steps, up to 30 falls,
    no frozen success test (the rollout tests want a controller that still falls from some
    initial states, so that the comparisons cover falls and resets)."""
    from benchmarks import sweep

    out = tmp_path_factory.mktemp("sweep")
    rc = sweep.main(["--algos", "im-q-discrete", "--seeds", "3", "--quiet", "--out", str(out),
                     "--set", "protocol.test_trials=0",
                     "--set", "protocol.success_steps=80", "--set", "protocol.max_failures=30",
                     "--set", "protocol.chunk_steps=256", "--set", "agent.replay_size=256"])
    assert rc == 0
    with np.load(out / "runs_im-q-discrete.npz") as d:
        assert d["success"].any(), "the fixture sweep needs a successful run"
    return out


@pytest.fixture(scope="module")
def exported(sweep_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("exp") / "ctl"
    assert X.main(["--from", str(sweep_dir), "--algo", "im-q-discrete", "--out", str(out)]) == 0
    return out


def _jax_policy(sweep_dir, run):
    doc = json.loads((sweep_dir / "results.json").read_text())
    cfg = C.from_dict(doc["configs"]["im-q-discrete"])
    with np.load(sweep_dir / "runs_im-q-discrete.npz") as d:
        q = elm.ELM(*(jnp.asarray(d[f"q_{f}"][run]) for f in ("w", "b", "beta")))
        a = elm.ELM(*(jnp.asarray(d[f"actor_{f}"][run]) for f in ("w", "b", "beta")))
    st = agent.init(jax.random.PRNGKey(0), cfg.agent)._replace(q=q, actor=a)
    return cfg, st


def _jax_rollout(cfg, st, inits, steps, jit=True):
    """Greedy rollout in JAX with envs.twip; after a fall, the next of ``inits``.
    ``jit=False`` runs it op by op (eagerly), a Python loop over the same step."""
    from envs import twip
    from imqelm_jax.protocol import env_params

    _, params = env_params(cfg)
    inits = jnp.asarray(inits)

    def body(carry, _):
        s, nf = carry
        obs = twip.observe(s)
        force = agent.act_greedy(st, obs, cfg.agent) * params.max_force
        _, s2, _, done, _ = twip.step(None, s, force, params)
        nf2 = nf + done.astype(jnp.int32)
        reset = twip.from_vector(inits[nf2 % inits.shape[0]], 0)
        s3 = jax.tree.map(lambda a, b: jnp.where(done, a, b), reset, s2)
        return (s3, nf2), (obs, force, done)

    carry = (twip.from_vector(inits[0], 0), jnp.zeros((), jnp.int32))
    if jit:
        _, (obs, force, done) = jax.jit(
            lambda c: jax.lax.scan(body, c, None, length=steps))(carry)
        return np.asarray(obs), np.asarray(force), np.asarray(done)
    rows = []
    for _ in range(steps):
        carry, row = body(carry, None)
        rows.append([np.asarray(v) for v in row])
    return tuple(np.asarray(col) for col in zip(*rows, strict=True))


def _inits(n, seed=1):
    rng = np.random.default_rng(seed)
    half = np.asarray([0.05, 0.05, 0.05, 0.05, 0.0, 0.0], np.float32)
    return (rng.uniform(-1, 1, (n, 6)) * half).astype(np.float32)


def test_files_and_format(exported, sweep_dir):
    names = sorted(p.name for p in exported.iterdir())
    assert names == ["controller.h", "controller.json", "controller.npz"]
    doc = json.loads((exported / "controller.json").read_text())
    assert doc["format"] == "imqelm-controller" and doc["format_version"] == 3
    assert doc["kind"] == "q_elm"
    assert [o["name"] for o in doc["obs"]] == ["theta", "theta_dot", "x", "x_dot"]
    assert [o["unit"] for o in doc["obs"]] == ["rad", "rad/s", "m", "m/s"]
    p = doc["provenance"]
    with np.load(sweep_dir / "runs_im-q-discrete.npz") as d:
        first = int(np.flatnonzero(d["success"])[0])
        assert p["run_index"] == first and p["succeeded"] is True  # default: first success
        np.testing.assert_array_equal(np.asarray(doc["q"]["beta"], np.float32),
                                      d["q_beta"][first])
    assert p["algorithm"] == "im-q-discrete" and p["seed"] == 0
    assert doc["max_force_N"] == 2.0 and doc["env"]["dt"] == 0.01
    assert doc["policy"] == "q_greedy" and doc["q_head"] == "value_force"
    # im-q-discrete's config has no actor_obs_scale: the action ELM's is obs_scale
    assert doc["actor_obs_scale"] == doc["obs_scale"]
    with np.load(exported / "controller.npz") as z:
        np.testing.assert_array_equal(z["actor_obs_scale"], np.float32(doc["obs_scale"]))
        np.testing.assert_array_equal(z["q_w"], np.asarray(doc["q"]["w"], np.float32))
        np.testing.assert_array_equal(z["actor_beta"],
                                      np.asarray(doc["actor"]["beta"], np.float32))


def test_numpy_matches_jax_greedy(exported, sweep_dir):
    ctl = nc.load(exported / "controller.json")
    run = ctl.meta["provenance"]["run_index"]
    cfg, st = _jax_policy(sweep_dir, run)
    obs, force, _ = _jax_rollout(cfg, st, _inits(40), 400)
    assert len(np.unique(force)) == 2  # both levels occur
    # also states off the rollout, spread over the whole observation box
    rng = np.random.default_rng(3)
    extra = (rng.uniform(-1, 1, (200, 4)) * [0.2, 2.0, 0.5, 1.0]).astype(np.float32)
    states = np.concatenate([obs, extra])
    jax_f = np.asarray(jax.vmap(lambda o: agent.act_greedy(st, o, cfg.agent))(states)) * 2.0
    jax_q = np.asarray(jax.vmap(lambda o: agent.q_values(st.q, o, cfg.agent))(states))
    np_f = np.asarray([ctl.force(o) for o in states], np.float32)
    np_q = np.asarray([ctl.q_values(o) for o in states])
    np.testing.assert_allclose(np_q, jax_q, rtol=1e-5, atol=1e-5)
    diff = np_f != jax_f
    gap = np.abs(jax_q[:, 0] - jax_q[:, 1])
    assert np.all(gap[diff] < 1e-5), "actions differ away from a tie"
    assert diff.sum() <= 2


def _numpy_rollout(ctl, inits, steps):
    y, nf = inits[0].copy(), 0
    obs, forces, dones = [], [], []
    for _ in range(steps):
        obs.append(y[:4].copy())
        f = ctl.force(y[:4])
        y, _, done = nc.step(y, f, ctl.env)
        forces.append(f)
        dones.append(done)
        if done:
            nf += 1
            y = inits[nf % len(inits)].copy()
    return np.asarray(obs), np.asarray(forces, np.float32), np.asarray(dones)


def test_numpy_rollout_follows_jax(exported, sweep_dir):
    """200 closed-loop steps (with falls and resets) of the exported controller in NumPy
    against the same weights in JAX, run eagerly: the same actions at every step and the
    same states to float32 round-off."""
    ctl = nc.load(exported)
    cfg, st = _jax_policy(sweep_dir, ctl.meta["provenance"]["run_index"])
    inits = _inits(30, seed=5)
    j_obs, j_force, j_done = _jax_rollout(cfg, st, inits, 200, jit=False)
    n_obs, n_force, n_done = _numpy_rollout(ctl, inits, 200)
    np.testing.assert_array_equal(n_force, j_force)
    np.testing.assert_array_equal(n_done, j_done)
    np.testing.assert_allclose(n_obs, j_obs, rtol=1e-5, atol=1e-6)
    assert 1 <= n_done.sum() < 30  # trials of some length, ended by falls


def test_numpy_rollout_follows_jitted_jax(exported, sweep_dir):
    """Against the jit-compiled rollout (what the protocol runs) XLA's fusion rounds some
    float32 operations differently (1 ulp per step); the upright robot is open-loop
    unstable (about e^(11 t)), so the states agree tightly only for a while."""
    ctl = nc.load(exported)
    cfg, st = _jax_policy(sweep_dir, ctl.meta["provenance"]["run_index"])
    inits = _inits(30, seed=5)
    j_obs, j_force, _ = _jax_rollout(cfg, st, inits, 200, jit=True)
    n_obs, n_force, _ = _numpy_rollout(ctl, inits, 200)
    np.testing.assert_array_equal(n_force[:40], j_force[:40])
    np.testing.assert_allclose(n_obs[:40], j_obs[:40], rtol=1e-4, atol=1e-4)


def test_numpy_dynamics_match_envs_twip():
    from envs import twip

    p = twip.default_params()
    env = {k: float(v) for k, v in vars(p).items() if not k.startswith("_")}
    rng = np.random.default_rng(0)
    for _ in range(20):
        y = (rng.uniform(-1, 1, 6) * [0.2, 2, 1, 1, 0.5, 1]).astype(np.float32)
        u = (rng.uniform(-1, 1, 2) * 0.04).astype(np.float32)
        np.testing.assert_allclose(nc.dynamics(y, u, env), np.asarray(twip.dynamics(y, u, p)),
                                   rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(nc.integrate(y, u, env),
                                   np.asarray(twip.integrate(y, u, p)), rtol=1e-5, atol=1e-6)


def test_numpy_controller_imports_no_jax(exported):
    code = (
        "import sys\n"
        "from imqelm_jax import numpy_controller as nc\n"
        f"c = nc.load({str(exported)!r})\n"
        "print(c.force([0.01, 0.0, 0.0, 0.0]))\n"
        "r = nc.run_trial(c, max_steps=100)\n"
        "bad = [m for m in sys.modules if m == 'jax' or m.startswith(('jax.', 'jaxlib'))]\n"
        "assert not bad, bad\n"
        "print('ok', r['steps'])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "ok" in out.stdout


def _compile(header_dir, tmp_path):
    """A tiny C main around controller.h: reads observations from stdin, prints the
    force, Q for every level, and the action ELM's level."""
    gcc = shutil.which("gcc")
    assert gcc, "gcc is required for this test"
    main_c = tmp_path / "main.c"
    main_c.write_text(
        '#include <stdio.h>\n#include "controller.h"\n'
        "int main(void) {\n  float o[4];\n"
        '  while (scanf("%f %f %f %f", &o[0], &o[1], &o[2], &o[3]) == 4) {\n'
        '    printf("%.9g", imqelm_force(o));\n'
        "    for (int k = 0; k < IMQELM_N_LEVELS; ++k)\n"
        '      printf(" %.9g", imqelm_q_value(o, imqelm_force_levels[k]));\n'
        '    printf(" %.9g\\n", imqelm_actor_level(o));\n'
        "  }\n  return 0;\n}\n")
    exe = tmp_path / "ctl"
    cc = subprocess.run([gcc, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror",
                         "-I", str(header_dir), str(main_c), "-o", str(exe), "-lm"],
                        capture_output=True, text=True)
    assert cc.returncode == 0, cc.stderr

    def run_c(obs):
        text = "\n".join(" ".join(f"{v:.9g}" for v in o) for o in obs) + "\n"
        r = subprocess.run([str(exe)], input=text, capture_output=True, text=True,
                           timeout=30)
        assert r.returncode == 0, r.stderr
        return np.asarray([[float(v) for v in ln.split()] for ln in r.stdout.splitlines()])

    return run_c


def _obs(n, seed):
    rng = np.random.default_rng(seed)
    return (rng.uniform(-1, 1, (n, 4)) * [0.2, 2.0, 0.5, 1.0]).astype(np.float32)


def test_c_header_matches_python(exported, tmp_path):
    run_c = _compile(exported, tmp_path)
    ctl = nc.load(exported)
    obs = _obs(64, 7)
    got = run_c(obs)
    assert got.shape == (64, 2 + len(ctl.force_levels))
    py_q = np.asarray([ctl.q_values(o) for o in obs])
    np.testing.assert_allclose(got[:, 1:-1], py_q, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(got[:, -1], [ctl.actor_level(o) for o in obs],
                               rtol=1e-4, atol=1e-6)
    py_f = np.asarray([ctl.force(o) for o in obs])
    tie = np.abs(py_q[:, 0] - py_q[:, 1]) < 1e-4 * np.abs(py_q).max(axis=1)
    np.testing.assert_allclose(got[~tie, 0], py_f[~tie], rtol=1e-4)
    assert set(np.unique(got[:, 0])) <= {-2.0, 2.0}


# ------------------------------------------------------------------ errors


def _err(capsys, argv):
    rc = X.main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err and err.startswith("error: ")
    return err


def test_error_missing_and_foreign(sweep_dir, tmp_path, capsys):
    out = str(tmp_path / "o")
    err = _err(capsys, ["--from", str(tmp_path / "nope"), "--out", out])
    assert "nope" in err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "results.json: missing" in _err(capsys, ["--from", str(empty), "--out", out])

    trunc = tmp_path / "trunc"
    shutil.copytree(sweep_dir, trunc)
    text = (trunc / "results.json").read_text()
    (trunc / "results.json").write_text(text[: len(text) // 2])
    err = _err(capsys, ["--from", str(trunc), "--out", out])
    assert "results.json" in err and "not valid JSON" in err

    (trunc / "results.json").write_text(json.dumps({"hello": 1}))
    err = _err(capsys, ["--from", str(trunc), "--out", out])
    assert "not a benchmarks.sweep results file" in err

    shutil.copy(sweep_dir / "results.json", trunc / "results.json")
    npz = trunc / "runs_im-q-discrete.npz"
    data = npz.read_bytes()
    npz.write_bytes(data[: len(data) // 2])
    err = _err(capsys, ["--from", str(trunc), "--out", out])
    assert "runs_im-q-discrete.npz" in err and "not a readable .npz" in err

    np.savez(npz, something=np.zeros(3))
    err = _err(capsys, ["--from", str(trunc), "--out", out])
    assert "runs_im-q-discrete.npz" in err and "missing arrays" in err

    err = _err(capsys, ["--from", str(sweep_dir), "--algo", "q-discrete", "--out", out])
    assert "runs_q-discrete.npz: missing" in err
    assert not Path(out).exists()


def test_error_out_exists_never_overwritten(sweep_dir, exported, capsys):
    before = {p.name: p.read_bytes() for p in exported.iterdir()}
    err = _err(capsys, ["--from", str(sweep_dir), "--out", str(exported)])
    assert "already exists" in err and "--force" in err
    assert {p.name: p.read_bytes() for p in exported.iterdir()} == before


def test_force_overwrites(sweep_dir, tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    (out / "controller.json").write_text("old")
    assert X.main(["--from", str(sweep_dir), "--out", str(out), "--force"]) == 0
    assert json.loads((out / "controller.json").read_text())["format"] == "imqelm-controller"


def test_unsuccessful_run_refused(sweep_dir, tmp_path, capsys):
    src = tmp_path / "fail"
    shutil.copytree(sweep_dir, src)
    with np.load(src / "runs_im-q-discrete.npz") as d:
        arrays = {k: d[k] for k in d.files}
    arrays["success"] = np.zeros_like(arrays["success"])
    np.savez(src / "runs_im-q-discrete.npz", **arrays)
    out = str(tmp_path / "o")
    err = _err(capsys, ["--from", str(src), "--out", out])
    assert "none succeeded" in err and "--allow-unsuccessful" in err
    err = _err(capsys, ["--from", str(src), "--run", "1", "--out", out])
    assert "run 1 never balanced" in err
    assert "out of range" in _err(capsys, ["--from", str(src), "--run", "9", "--out", out])
    assert not Path(out).exists()
    assert X.main(["--from", str(src), "--run", "1", "--allow-unsuccessful",
                   "--out", out]) == 0
    doc = json.loads((Path(out) / "controller.json").read_text())
    assert doc["provenance"]["succeeded"] is False and doc["provenance"]["run_index"] == 1
    assert "UNSUCCESSFUL" in (Path(out) / "controller.h").read_text()


def test_cli_subprocess_no_traceback(tmp_path):
    out = subprocess.run([sys.executable, "-m", "imqelm_jax.export", "--from",
                          str(tmp_path / "missing"), "--out", str(tmp_path / "o")],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr and "missing" in out.stderr


def test_loader_rejects_other_versions(exported, tmp_path):
    doc = json.loads((exported / "controller.json").read_text())
    doc["format_version"] = 99
    p = tmp_path / "controller.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(nc.FormatError, match="format_version 99"):
        nc.load(p)
    doc["format"] = "other"
    p.write_text(json.dumps(doc))
    with pytest.raises(nc.FormatError, match="not an imqelm-controller"):
        nc.load(p)
    doc["format"], doc["format_version"], doc["kind"] = "imqelm-controller", 2, "other"
    p.write_text(json.dumps(doc))
    with pytest.raises(nc.FormatError, match="field 'kind' is 'other'"):
        nc.load(p)


def test_loader_reads_version_1(exported, tmp_path):
    """A version-1 file (before "kind") is a Q-reading one and loads as before."""
    doc = json.loads((exported / "controller.json").read_text())
    del doc["kind"]
    doc["format_version"] = 1
    (tmp_path / "controller.json").write_text(json.dumps(doc))
    old, new = nc.load(tmp_path), nc.load(exported)
    assert old.kind == "q_elm"
    obs = _obs(16, 2)
    assert [old.force(o) for o in obs] == [new.force(o) for o in obs]


def test_actor_policy_numpy_c_jax(exported, sweep_dir, tmp_path):
    """``policy = "actor_nearest"`` (training with ``behaviour = "actor"``): the action
    ELM rounded to the nearest level, the same in NumPy, C and ``agent.act_greedy``."""
    import dataclasses

    doc = json.loads((exported / "controller.json").read_text())
    doc["policy"] = "actor_nearest"
    doc["force_levels"] = [-1.0, -0.5, 0.0, 0.5, 1.0]
    d = tmp_path / "actor"
    d.mkdir()
    (d / "controller.json").write_text(json.dumps(doc))
    (d / "controller.h").write_text(X.c_header(doc))
    ctl = nc.load(d)
    cfg, st = _jax_policy(sweep_dir, doc["provenance"]["run_index"])
    a_cfg = dataclasses.replace(cfg.agent, behaviour="actor",
                                force_levels=tuple(doc["force_levels"]))
    obs = _obs(128, 11)
    jax_f = np.asarray(jax.vmap(lambda o: agent.act_greedy(st, o, a_cfg))(obs)) * 2.0
    np_f = np.asarray([ctl.force(o) for o in obs], np.float32)
    c_f = _compile(d, tmp_path)(obs)[:, 0]
    u = np.asarray([ctl.actor_level(o) for o in obs])
    # a tie: u half-way between two levels
    tie = np.abs(np.abs(u[:, None] - np.asarray(doc["force_levels"])).min(1) - 0.25) < 1e-5
    np.testing.assert_array_equal(np_f[~tie], jax_f[~tie])
    np.testing.assert_allclose(c_f[~tie], np_f[~tie], rtol=1e-4)
    assert len(np.unique(np_f)) >= 2


# ------------------------------------------------------------------ actor_obs_scale

#: the action ELM's own input divisors, different from obs_scale (the evaluation ELM's)
WIDE = (0.1, 1.0, 1.0, 1.0)
LEVELS5 = (-1.0, -0.5, 0.0, 0.5, 1.0)


@pytest.fixture(scope="module")
def imqelm_results(sweep_dir, tmp_path_factory):
    """A results folder of ``im-q-elm`` (``imqelm.IMQELMConfig``) whose action ELM has its
    own input scale: the fixture sweep's robot, and two runs of untrained weights from
    ``imqelm.init`` (the evaluation ELM's output weights random), written the way
    ``benchmarks.sweep`` writes them; no training, so it is fast."""
    from imqelm_jax import imqelm

    base = json.loads((sweep_dir / "results.json").read_text())
    cfg = C.Config(algo="im-q-elm", agent=imqelm.IMQELMConfig(actor_obs_scale=WIDE,
                                                               force_levels=LEVELS5))
    assert cfg.agent.obs_scale != WIDE
    rng = np.random.default_rng(0)
    runs = {k: [] for k in X.ELM_ARRAYS}
    for r in range(2):
        st = imqelm.init(jax.random.PRNGKey(10 + r), cfg.agent)
        for net in ("q", "actor"):
            for f in ("w", "b", "beta"):
                runs[f"{net}_{f}"].append(np.asarray(getattr(getattr(st, net), f)))
        runs["q_beta"][-1] = rng.normal(0, 1, runs["q_beta"][-1].shape).astype(np.float32)
    runs = {k: np.stack(v) for k, v in runs.items()}
    runs.update(success=np.ones(2, bool), failures=np.asarray([3, 5]),
                steps=np.asarray([400, 500]))
    out = tmp_path_factory.mktemp("imqelm_results")
    doc = {**base, "configs": {"im-q-elm": C.to_dict(cfg)}, "algorithms": {"im-q-elm": {}}}
    (out / "results.json").write_text(json.dumps(doc))
    np.savez(out / "runs_im-q-elm.npz", **runs)
    return out, cfg


def _imqelm_policy(results_dir, cfg, run):
    from imqelm_jax import imqelm

    with np.load(results_dir / "runs_im-q-elm.npz") as d:
        q = elm.ELM(*(jnp.asarray(d[f"q_{f}"][run]) for f in ("w", "b", "beta")))
        a = elm.ELM(*(jnp.asarray(d[f"actor_{f}"][run]) for f in ("w", "b", "beta")))
    return imqelm.init(jax.random.PRNGKey(0), cfg.agent)._replace(q=q, actor=a)


def _imqelm_forces(st, agent_cfg, obs, max_force):
    from imqelm_jax import imqelm

    return np.asarray(jax.vmap(lambda o: imqelm.act_greedy(st, o, agent_cfg))(obs)) * max_force


def _no_tie(ctl, obs):
    """States whose action ELM output is not half-way between two levels."""
    u = np.asarray([ctl.actor_level(o) for o in obs])
    d = np.sort(np.abs(u[:, None] - ctl.force_levels[None, :]), axis=1)
    return d[:, 1] - d[:, 0] > 1e-4


def test_actor_obs_scale_exported_numpy_c_jax(imqelm_results, tmp_path):
    """An ``im-q-elm`` run with ``actor_obs_scale`` != ``obs_scale``: the export carries
    the action ELM's own scale (JSON, npz, C), and the NumPy controller and the compiled
    header take ``imqelm.act_greedy``'s action."""
    src, cfg = imqelm_results
    out = tmp_path / "export"  # not "ctl": _compile writes its program there
    assert X.main(["--from", str(src), "--algo", "im-q-elm", "--run", "1",
                   "--out", str(out)]) == 0
    doc = json.loads((out / "controller.json").read_text())
    assert doc["actor_obs_scale"] == list(WIDE)
    assert doc["obs_scale"] == list(cfg.agent.obs_scale)
    assert doc["policy"] == "actor_nearest" and doc["force_levels"] == list(LEVELS5)
    with np.load(out / "controller.npz") as z:
        np.testing.assert_array_equal(z["actor_obs_scale"], np.float32(WIDE))
    assert "imqelm_actor_obs_scale[4]" in (out / "controller.h").read_text()
    ctl = nc.load(out)
    np.testing.assert_array_equal(ctl.actor_obs_scale, np.float32(WIDE))
    st = _imqelm_policy(src, cfg, 1)
    obs = _obs(128, 13)
    mf = doc["max_force_N"]
    jax_f = _imqelm_forces(st, cfg.agent, obs, mf)
    np_f = np.asarray([ctl.force(o) for o in obs], np.float32)
    ok = _no_tie(ctl, obs)
    assert ok.sum() >= 120
    np.testing.assert_array_equal(np_f[ok], jax_f[ok])
    got = _compile(out, tmp_path)(obs)
    np.testing.assert_allclose(got[:, -1], [ctl.actor_level(o) for o in obs],
                               rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(got[ok, 0], np_f[ok], rtol=1e-6)
    assert len(np.unique(np_f)) >= 3
    # the scale matters on these states: the action ELM on obs_scale acts otherwise
    import dataclasses

    old_f = _imqelm_forces(st, dataclasses.replace(cfg.agent, actor_obs_scale=()), obs, mf)
    assert np.sum(old_f != jax_f) >= 10


def test_document_without_actor_obs_scale_loads_as_before(imqelm_results, exported,
                                                          tmp_path):
    """A file written before ``actor_obs_scale``: the action ELM uses ``obs_scale`` (the
    NumPy controller and the C header made from it), as ``imqelm`` with the field empty."""
    import dataclasses

    src, cfg = imqelm_results
    doc = X.build(json.loads((src / "results.json").read_text()),
                  X.load_runs(src, "im-q-elm"), "im-q-elm", 0, str(src))
    del doc["actor_obs_scale"]
    d = tmp_path / "old"
    d.mkdir()
    (d / "controller.json").write_text(json.dumps(doc))
    # version 3 requires the field; a version-2 file (before it) loads without
    with pytest.raises(nc.FormatError, match="actor_obs_scale"):
        nc.load(d)
    doc["format_version"] = 2
    (d / "controller.json").write_text(json.dumps(doc))
    (d / "controller.h").write_text(X.c_header(doc))
    ctl = nc.load(d)
    np.testing.assert_array_equal(ctl.actor_obs_scale, ctl.obs_scale)
    old_cfg = dataclasses.replace(cfg.agent, actor_obs_scale=())
    obs = _obs(96, 17)
    jax_f = _imqelm_forces(_imqelm_policy(src, cfg, 0), old_cfg, obs, doc["max_force_N"])
    np_f = np.asarray([ctl.force(o) for o in obs], np.float32)
    ok = _no_tie(ctl, obs)
    np.testing.assert_array_equal(np_f[ok], jax_f[ok])
    np.testing.assert_allclose(_compile(d, tmp_path)(obs)[ok, 0], np_f[ok], rtol=1e-6)
    # and an old im-q-discrete export (actor_obs_scale equal to obs_scale anyway)
    old = json.loads((exported / "controller.json").read_text())
    del old["actor_obs_scale"]
    old["format_version"] = 2
    e = tmp_path / "old_discrete"
    e.mkdir()
    (e / "controller.json").write_text(json.dumps(old))
    a, b = nc.load(e), nc.load(exported)
    assert [a.force(o) for o in obs] == [b.force(o) for o in obs]
    assert [a.actor_level(o) for o in obs] == [b.actor_level(o) for o in obs]


def test_results_without_actor_obs_scale_field(imqelm_results, tmp_path, capsys):
    """An agent config from before the field (absent) or with it empty exports the
    action ELM with ``obs_scale``; a malformed one is refused in one line."""
    src, _ = imqelm_results
    dst = tmp_path / "src"
    shutil.copytree(src, dst)
    doc = json.loads((dst / "results.json").read_text())
    for value in (None, []):
        agent_cfg = doc["configs"]["im-q-elm"]["agent"]
        if value is None:
            del agent_cfg["actor_obs_scale"]
        else:
            agent_cfg["actor_obs_scale"] = value
        (dst / "results.json").write_text(json.dumps(doc))
        out = tmp_path / f"o{value is None}"
        assert X.main(["--from", str(dst), "--algo", "im-q-elm", "--out", str(out)]) == 0
        exp = json.loads((out / "controller.json").read_text())
        assert exp["actor_obs_scale"] == exp["obs_scale"]
        assert "imqelm_actor_obs_scale" in (out / "controller.h").read_text()
    doc["configs"]["im-q-elm"]["agent"]["actor_obs_scale"] = [0.1, 1.0]
    (dst / "results.json").write_text(json.dumps(doc))
    err = _err(capsys, ["--from", str(dst), "--algo", "im-q-elm", "--out",
                        str(tmp_path / "bad")])
    assert "results.json" in err and "actor_obs_scale" in err
    assert not (tmp_path / "bad").exists()


def test_loader_rejects_a_malformed_actor_obs_scale(exported, tmp_path):
    doc = json.loads((exported / "controller.json").read_text())
    doc["actor_obs_scale"] = [1.0, 2.0]
    (tmp_path / "controller.json").write_text(json.dumps(doc))
    with pytest.raises(nc.FormatError, match="actor_obs_scale must hold 4 numbers"):
        nc.load(tmp_path)

import json
import subprocess
import sys

import pytest

from benchmarks import robustness

# training small enough for a test: 3 runs of the ELM actor-critic to a 100-step success
# (all 3 succeed at these seeds, so the evaluation path runs)
TRAIN = ["--seeds", "3", "--algos", "elm-ac-grad", "--set", "protocol.success_steps=100",
         "--set", "protocol.max_failures=60", "--set", "protocol.chunk_steps=256"]
EVAL = ["--trials", "2", "--param-levels", "0.3", "--noise-levels", "0.01",
        "--push-levels", "0.05,0.5", "--push-interval", "50", "--lqr-trials", "8", "--quiet"]
KINDS = {"nominal", "m", "L", "R", "friction", "noise", "push"}


def test_end_to_end_train_then_evaluate_then_reevaluate_from_the_folder(tmp_path, capsys):
    out = tmp_path / "rob"
    assert robustness.main(TRAIN + EVAL + ["--out", str(out)]) == 0
    doc = json.loads((out / "robustness.json").read_text())
    r = doc["algorithms"]["elm-ac-grad"]
    assert r["n_runs"] == 3 and r["n_evaluated"] == r["n_trained_successes"] > 0
    assert doc["spec"]["steps"] == 100  # the protocol's success length
    labels = list(doc["conditions"])
    assert labels[0] == "nominal" and len(labels) == 1 + 4 * 2 + 1 + 2
    assert len(r["rows"]) == len(labels)
    # the schema: conditions {name: {kind, level}}, fractions {name: {algo: f}}
    conds = doc["conditions"]
    assert {c["kind"] for c in conds.values()} == KINDS
    assert conds["nominal"] == {**conds["nominal"], "kind": "nominal", "level": 0.0}
    assert conds["m -30 %"]["kind"] == "m" and conds["m -30 %"]["level"] == pytest.approx(-0.3)
    assert conds["friction +30 %"]["level"] == pytest.approx(0.3)
    noise = [c for c in conds.values() if c["kind"] == "noise"]
    assert [c["level"] for c in noise] == [0.01]  # sigma_theta in rad
    assert sorted(c["level"] for c in conds.values() if c["kind"] == "push") == [0.05, 0.5]
    assert list(doc["fractions"]) == labels
    for name, k in zip(labels, range(len(labels)), strict=True):
        assert set(doc["fractions"][name]) == {"elm-ac-grad", "lqr"}
        assert doc["fractions"][name]["elm-ac-grad"] == r["rows"][k]["fraction"]
    for row in r["rows"]:
        assert row["n_trials"] == 2 * r["n_evaluated"] and 0 <= row["fraction"] <= 1
        for m in ("rms_theta_dot", "rms_force_change"):
            v = row[f"{m}_median"]
            assert (v is None and row["n_balanced"] == 0) or v >= 0
    assert len(r["per_controller_balanced"]) == r["n_evaluated"]
    # the reference LQR: one controller, --lqr-trials trials in every condition; it balances
    # the nominal robot, the +-30 % robots and the noise, and its chatter is a number
    ref = doc["algorithms"]["lqr"]
    assert ref["reference"] and ref["n_trials"] == 8 and len(ref["rows"]) == len(labels)
    for name in labels:
        if conds[name]["kind"] != "push" or conds[name]["level"] <= 0.05:
            assert doc["fractions"][name]["lqr"] == 1.0, name
    assert ref["rows"][0]["rms_theta_dot_median"] > 0
    assert ref["design"]["q_diag"] == [100.0, 1.0, 10.0, 1.0] and ref["design"]["r"] == 1.0
    table = (out / "robustness.txt").read_text()
    assert "nominal" in table and "push 0.5 N s" in table
    assert "bootstrap over controllers and trials" in table
    for row in r["rows"]:  # the interval the table prints holds the fraction
        lo, hi = row["ci95_two_way_bootstrap"]
        assert lo <= row["fraction"] <= hi
    assert "lqr" in table and "rms theta_dot" in table and "rms force change" in table
    assert "elm-ac-grad" in capsys.readouterr().out
    assert (out / "figures" / "robustness.png").is_file()
    assert (out / "figures" / "robustness.svg").is_file()
    # the training was kept as a sweep-style folder: --from re-evaluates, same numbers
    again = tmp_path / "again"
    assert robustness.main(["--from", str(out)] + EVAL + ["--out", str(again)]) == 0
    doc2 = json.loads((again / "robustness.json").read_text())
    r2 = doc2["algorithms"]["elm-ac-grad"]
    assert r2["run_indices"] == r["run_indices"]
    assert r2["per_controller_balanced"] == r["per_controller_balanced"]


@pytest.mark.parametrize("args,message", [
    (["--trials", "0"], "--trials must be an integer in [1, 10000]"),
    (["--trials", "x"], "--trials must be an integer"),
    (["--param-levels", "0.1,1.5"], "--param-levels must be a number in (0, 0.9]"),
    (["--noise-levels", ""], "--noise-levels must list at least one number"),
    (["--push-levels", "-1"], "--push-levels must be a number in (0, 100]"),
    (["--push-interval", "0"], "--push-interval must be an integer in [1, 1000000]"),
    (["--motor-levels", "0.2,2"], "--motor-levels must be a number in (0, 0.9]"),
    (["--battery-volts", "x"], "--battery-volts must be a number"),
    (["--noise-rate-ratio", "nan"], "--noise-rate-ratio must be a number in [0, 1000]"),
    (["--lqr-trials", "0"], "--lqr-trials must be an integer in [1, 10000]"),
    (["--lqr-trials", "1.5"], "--lqr-trials must be an integer in [1, 10000]"),
    (["--seeds", "0"], "--seeds must be an integer"),
    (["--algos", "dqn"], "--algos: 'dqn' is not one of"),
    (["--set", "protocol.test_trials=101"], "protocol.test_trials must be an integer in"),
    (["--from", "/nonexistent/folder"], "--from: /nonexistent/folder is not a folder"),
])
def test_bad_input_exits_2_with_one_line(args, message, tmp_path, capsys):
    assert robustness.main(args + ["--out", str(tmp_path), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err


def test_from_a_folder_that_is_not_a_sweep_exits_2(tmp_path, capsys):
    assert robustness.main(["--from", str(tmp_path), "--quiet"]) == 2
    assert "results.json is missing" in capsys.readouterr().err
    (tmp_path / "results.json").write_text(json.dumps({"configs": {}}))
    assert robustness.main(["--from", str(tmp_path), "--quiet"]) == 2
    assert "not a benchmarks.sweep results file" in capsys.readouterr().err


def test_bad_input_from_the_command_line_has_no_traceback(tmp_path):
    p = subprocess.run([sys.executable, "-m", "benchmarks.robustness", "--trials", "-3",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "--trials must be an integer" in p.stderr


def test_table_marks_nan_trials():
    doc = {"env": "twip", "spec": {"steps": 100}, "trials": 1,
           "conditions": [{"label": "nominal"}, {"label": "R -30 %"}],
           "algorithms": {"x": {"n_evaluated": 2, "n_runs": 4, "rows": [
               {"n_trials": 2, "fraction": 1.0, "ci95_wilson": [0.3, 1.0], "n_nonfinite": 0},
               {"n_trials": 2, "fraction": 0.0, "ci95_wilson": [0.0, 0.7],
                "n_nonfinite": 2}]}}}
    t = robustness.format_table(doc)
    assert "NaN 2" in t and "Chatter" in t and "100.0 % [30, 100]" in t and "x 2 of 4" in t


def test_a_checkpoint_of_an_older_format_is_refused_by_name(tmp_path, monkeypatch):
    # checkpoints written before RunState gained `hyper` (format v1) cannot be restored:
    # one clear line, not an orbax traceback
    import jax
    import jax.numpy as jnp

    from imqelm_jax import checkpoint, protocol
    from imqelm_jax import config as C

    cfg = C.for_algo(C.preset("paper"), "elm-ac-grad")
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(3), i))(jnp.arange(2))
    state = jax.vmap(lambda k: protocol.init_run(k, cfg))(keys)
    old = {k: v for k, v in state._asdict().items() if k != "hyper"}
    monkeypatch.setattr(checkpoint, "VERSION", 1)
    checkpoint.save(tmp_path / "checkpoints" / "elm-ac-grad", old, robustness.FINISHED, {})
    monkeypatch.undo()
    (tmp_path / "results.json").write_text(json.dumps(
        {"n_runs": 2, "seed": 3, "configs": {"elm-ac-grad": C.to_dict(cfg)}}))
    with pytest.raises(robustness.UsageError, match="v2 checkpoint"):
        robustness.load_sweep(tmp_path, None, lambda m: None)


def test_default_conditions_are_the_modules_and_cover_the_robustness_claim():
    from imqelm_jax import robustness as rb

    opts = robustness.check_args(robustness.parse_args([]))
    cli = rb.cases(opts["param_levels"], opts["noise_levels"], opts["noise_rate_ratio"],
                   opts["push_levels"])
    assert [c.label for c in cli] == [c.label for c in rb.cases()]
    names = robustness.condition_names(cli)
    kinds = {(c["kind"], round(c["level"], 6)) for c in names.values()}
    for p in ("m", "L", "R", "friction"):
        assert {(p, -0.3), (p, 0.3)} <= kinds
    assert {("noise", 0.005), ("noise", 0.01)} <= kinds
    assert {("push", 0.005), ("push", 0.01), ("push", 0.02)} <= kinds  # up to 0.02 N s


def test_condition_names_are_unique():
    from imqelm_jax import robustness as rb

    cs = rb.cases((0.1,), (0.01, 0.0100000001), 10.0, (0.05,))
    names = robustness.condition_names(cs)
    assert len(names) == len(cs)
    assert list(names)[-3:] == ["noise 0.01 rad, 0.1 rad/s", "noise 0.01 rad, 0.1 rad/s (2)",
                                "push 0.05 N s"]


def _target_doc(nominal, r_minus, thd, ref_thd):
    row = lambda f, t=0.1: {"n_trials": 4, "fraction": f, "ci95_wilson": [0, 1],  # noqa: E731
                            "n_nonfinite": 0, "rms_theta_dot_median": t,
                            "rms_force_change_median": 1.0, "n_balanced": 4,
                            "rms_theta_dot_median_ci95": [t, t],
                            "rms_force_change_median_ci95": [1.0, 1.0]}
    conds = {"nominal": {"label": "nominal", "group": "nominal", "size": 0.0},
             "R -30 %": {"label": "R -30 %", "group": "R", "size": -0.3},
             "push 0.05 N s": {"label": "push 0.05 N s", "group": "push", "size": 0.05}}
    return {"env": "nxtway", "spec": {"steps": 100}, "trials": 2, "conditions": conds,
            "algorithms": {
                "im-q-elm": {"n_evaluated": 2, "n_runs": 2,
                             "rows": [row(nominal, thd), row(r_minus), row(0.0)]},
                "lqr": {"reference": True, "n_evaluated": 1, "n_runs": 1, "n_trials": 4,
                        "rows": [row(1.0, ref_thd), row(1.0), row(1.0)]}}}


def test_targets_name_each_condition_and_the_chatter_against_the_lqr():
    doc = _target_doc(nominal=0.995, r_minus=0.9, thd=0.3, ref_thd=0.1)
    rows = {t["what"]: t for t in robustness.targets(doc)}
    # a push beyond 0.02 N s is no target; the reference has none of its own
    assert set(rows) == {"nominal", "R -30 %", "rms_theta_dot nominal / lqr's",
                         "rms_force_change nominal / lqr's"}
    assert rows["nominal"]["met"] and not rows["R -30 %"]["met"]
    assert rows["rms_theta_dot nominal / lqr's"]["measured"] == "3.00"
    assert not rows["rms_theta_dot nominal / lqr's"]["met"]
    assert rows["rms_force_change nominal / lqr's"]["met"]
    doc["targets"] = robustness.targets(doc)
    table = robustness.format_table(doc)
    assert "Deployment targets" in table and "im-q-elm: 2 of 4 targets met" in table
    ok = _target_doc(nominal=1.0, r_minus=0.96, thd=0.2, ref_thd=0.1)
    assert all(t["met"] for t in robustness.targets(ok))


def test_the_clipped_lqr_has_the_learners_force_authority():
    """On the robot as built the learner's levels end at 0.25 of the force limit: the
    reference LQR is also evaluated with its force clipped there, and with that clip it
    balances no more often than with the whole range."""
    import numpy as np

    from imqelm_jax import config as C
    from imqelm_jax import robustness as rb

    cfg = C.preset("realistic")
    assert robustness.learner_force_range(cfg) == 0.25
    assert robustness.learner_force_range(C.preset("paper")) == 1.0
    cases = [rb.Case("nominal", 0.0, rb.Condition()), rb.Case("R", -0.3, rb.Condition(R=0.7))]
    opts = {"eval_seed": 1, "lqr_trials": 8}
    spec = rb.Spec(steps=300, push_interval=300)
    _, full = robustness.evaluate_lqr(cfg, cases, opts, spec)
    _, clipped = robustness.evaluate_lqr(cfg, cases, opts, spec, clip=0.25)
    assert np.asarray(full.success).all()
    assert (np.asarray(clipped.success) <= np.asarray(full.success)).all()
    assert not np.asarray(clipped.success).all()  # a start the clipped force cannot catch

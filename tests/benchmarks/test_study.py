"""The study's variants are well-formed configs; its CLI refuses bad input."""

import pytest

from benchmarks import study
from imqelm_jax import config as C


@pytest.mark.parametrize("name", list(study.VARIANTS))
def test_every_variant_is_a_valid_config_of_its_reading(name):
    _, overrides, env_over = study.VARIANTS[name]
    im, plain = study.pair_of(name)
    base = study.base_config(name)
    for algo in (im, plain):
        cfg = C.validate(C.with_overrides(C.for_algo(base, algo), overrides))
        for key, value in overrides.items():
            section = cfg.agent if key.startswith("agent.") else cfg.protocol
            got = getattr(section, key.split(".", 1)[1])
            if isinstance(value, str) and isinstance(got, tuple):  # "a,b,c" for a tuple
                value = tuple(float(v) for v in value.split(",")) if value else ()
            assert got == value
    assert C.for_algo(base, im).agent.intrinsic and not C.for_algo(base, plain).agent.intrinsic
    assert isinstance(env_over, dict)


def test_variants_taken_from_a_default_sweep_have_no_overrides():
    for name in study.FROM_SWEEP:
        assert study.VARIANTS[name][1] == {} and study.VARIANTS[name][2] == {}
    assert study.pair_of("paper") == ("im-q-elm", "q-elm")
    assert study.pair_of("grad-ac") == ("im-elm-ac-grad", "elm-ac-grad")
    assert study.pair_of("q-reading") == ("im-q-discrete", "q-discrete")
    assert set(study.VARIANT_PRESET) == set(study.VARIANTS)


def test_realistic_preset_moves_the_paper_variants_to_the_built_robot():
    real = study.base_config("paper", "realistic")
    assert real.env == "nxtway"
    assert real.agent.force_levels == C.preset("realistic").agent.force_levels
    assert study.base_config("control-one-draw", "realistic").env == "nxtway"
    assert study.base_config("grad-ac", "realistic").algo == "im-elm-ac-grad"  # its own preset


def test_bad_preset_exits_2(capsys):
    assert study.main(["--preset", "moon", "--seeds", "2"]) == 2
    assert "preset must be one of" in capsys.readouterr().err


def test_controls_do_not_learn():
    for name in ("control-no-learning", "control-random-search", "control-one-draw"):
        cfg = C.with_overrides(study.base_config(name), study.VARIANTS[name][1])
        assert cfg.algo == "im-q-elm" and cfg.agent.learn is False
    one = C.with_overrides(C.preset("paper"), study.VARIANTS["control-one-draw"][1])
    assert not one.agent.reinit_when_stuck
    for name in ("elm-ac-control-no-learning", "elm-ac-control-random-search",
                 "elm-ac-control-one-draw"):
        cfg = C.with_overrides(study.base_config(name), study.VARIANTS[name][1])
        assert (cfg.agent.lr_initial, cfg.agent.lr_final) == (0.0, 0.0)


def test_markdown_row_per_variant():
    fake = {"n_runs": 4, "success_rate": 0.5, "failures_median": 3.0,
            "failures_median_ci95": [1.0, 5.0], "balance_time_s_median": 0.1,
            "mean_trial_length": 42.0}
    r = {"description": "d", "algorithms": {"im": fake, "plain": fake},
         "im_minus_plain": {"success_rate_diff": 0.0, "success_rate_diff_ci95": [-0.1, 0.1]}}
    md = study.markdown({"paper": r, "q-reading": {**r, "description": "q"}}, 4, "twip")
    assert md.count("\n| paper |") == 1 and md.count("\n| q-reading |") == 1


@pytest.mark.parametrize("argv", [["--variants", "nope"], ["--seeds", "0"],
                                  ["--variants", "paper", "--set", "agent.stuck_diff=-1"]])
def test_bad_input_exits_2(argv, capsys, tmp_path):
    assert study.main([*argv, "--out", str(tmp_path), "--doc", str(tmp_path / "d.md")]) == 2
    assert "error:" in capsys.readouterr().err


def test_list(capsys):
    assert study.main(["--list"]) == 0
    assert "control-random-search" in capsys.readouterr().out

import json
from dataclasses import replace

import pytest

from imqelm_jax import config as C


@pytest.mark.parametrize("field,value,match", [
    ("gamma", 1.5, r"agent.gamma must be in \[0.0, 1.0\)"),
    ("kappa", 0.0, r"agent.kappa must be in \(0.0, 1.0\]"),
    ("gamma", "x", r"agent.gamma must be a number"),
    ("gamma", float("nan"), r"agent.gamma must be a finite number"),
    ("n_hidden", 0, r"agent.n_hidden must be an integer in \[1, 1024\]"),
    ("critic", "sgd", r"agent.critic must be one of"),
    ("min_noise", -1.0, r"agent.min_noise"),
])
def test_bad_agent_values_name_the_field(field, value, match):
    cfg = replace(C.Config(), agent=replace(C.Config().agent, **{field: value}))
    with pytest.raises(C.ConfigError, match=match):
        C.validate(cfg)


def test_bad_env_and_algo():
    with pytest.raises(C.ConfigError, match="env must be one of"):
        C.validate(replace(C.Config(), env="moon"))
    with pytest.raises(C.ConfigError, match="algo must be one of"):
        C.for_algo(C.Config(), "dqn")


def test_ablation_is_the_same_agent_with_im_off():
    a = C.for_algo(C.preset("paper"), "im-q-elm")
    b = C.for_algo(C.preset("paper"), "q-elm")
    assert a.agent.effective_xi > 0 and b.agent.effective_xi == 0
    assert replace(a.agent, intrinsic=False) == b.agent


def test_paper_preset_values():
    paper = C.preset("paper")  # the headline: the closed-form IM-Q-ELM
    assert paper.algo == "im-q-elm"
    assert (paper.agent.gamma, paper.agent.kappa, paper.agent.n_hidden) == (0.86, 0.92, 8)
    C.validate(paper)
    grad = C.preset("grad-ac")  # the gradient actor-critic reading
    a = grad.agent
    assert grad.algo == "im-elm-ac-grad"
    assert (a.gamma, a.n_hidden, a.reward, a.freeze_hidden) == (0.86, 8, "band", True)
    C.validate(grad)
    # each algorithm of the sweep gets its reading's config from the one preset
    assert C.for_algo(paper, "elm-ac-grad").agent == replace(a, intrinsic=False)
    assert C.for_algo(paper, "q-elm").agent == replace(paper.agent, intrinsic=False)
    # the baselines start from their own published defaults, not from the preset
    from imqelm_jax.baselines import adhdp, ase

    assert C.for_algo(paper, "adhdp").agent == adhdp.ADHDPConfig()
    assert C.for_algo(paper, "ase-ace").agent == ase.ASEConfig()


def test_renamed_and_retired_learners_are_refused_in_one_line():
    paper = C.to_dict(C.preset("paper"))
    for algo in ("im-q-discrete", "q-discrete"):
        with pytest.raises(C.ConfigError, match=f"'{algo}' .* retired in release") as e:
            C.from_dict({**paper, "algo": algo, "agent": {"temperature": 0.05}})
        assert "\n" not in str(e.value)
    # the first layout's im-q-elm was the discrete-action Q reading
    with pytest.raises(C.ConfigError, match="discrete-action Q reading .* retired"):
        C.from_dict({**paper, "agent": {"temperature": 0.05, "replay_size": 4096}})
    old_ac = C.to_dict(C.for_algo(C.preset("paper"), "im-elm-ac-grad"))
    with pytest.raises(C.ConfigError, match="renamed 'im-elm-ac-grad'"):
        C.from_dict({**old_ac, "algo": "im-elm-ac"})
    paper = C.preset("paper")
    assert C.from_dict(C.to_dict(paper)) == paper


def test_overrides_and_round_trip():
    cfg = C.with_overrides(C.Config(), {"agent.xi": "0.3", "protocol.max_failures": "7",
                                        "agent.intrinsic": "false"})
    assert cfg.agent.xi == 0.3 and cfg.protocol.max_failures == 7 and not cfg.agent.intrinsic
    assert C.from_dict(C.to_dict(cfg)) == cfg
    with pytest.raises(C.ConfigError, match="unknown config field"):
        C.with_overrides(C.Config(), {"agent.nope": 1})
    with pytest.raises(C.ConfigError, match="agent.xi must be a float"):
        C.with_overrides(C.Config(), {"agent.xi": "abc"})


def test_chunk_must_hold_whole_solve_blocks():
    cfg = replace(C.Config(), protocol=replace(C.ProtocolConfig(), chunk_steps=100))
    with pytest.raises(C.ConfigError, match="chunk_steps must be a multiple"):
        C.validate(cfg)


def test_realistic_preset_is_the_paper_learner_on_the_built_robot():
    real = C.validate(C.preset("realistic"))
    paper = C.preset("paper")
    assert (real.algo, real.env) == ("im-q-elm", "nxtway")
    levels = real.agent.force_levels
    assert len(levels) == 21 and max(levels) == 0.25 and min(levels) == -0.25
    # ... a long trial's ELMs kept for the next stall, and a long trial's rest neither
    # explored nor learned
    assert real.agent.keep_after == 1000 and paper.agent.keep_after == 0
    assert real.agent.commit_after == 1000 and paper.agent.commit_after == 5000
    # ... and no deadband on F (the paper preset's 0.1 is four of its levels wide)
    assert real.agent.actor_deadband == 0.0 and paper.agent.actor_deadband == 0.1
    # ... and the noise floor it was measured with (0.3 is more than its force range)
    assert real.agent.min_noise == 0.1 and paper.agent.min_noise == 0.3
    # ... and the one-step LSTD and the stall window of 200 it was measured with
    assert real.agent.critic_lambda == 0.0 and paper.agent.critic_lambda == 0.5
    assert real.agent.stuck_diff == 200 and paper.agent.stuck_diff == 800
    # ... and the action ELM's target clipped near its levels, the rate's cost in the reward
    assert real.agent.actor_clip == 0.45 and paper.agent.actor_clip == 2.0
    assert real.agent.rate_cost == 0.5 and paper.agent.rate_cost == 0.0
    assert replace(real.agent, force_levels=paper.agent.force_levels, keep_after=0,
                   commit_after=5000, actor_deadband=0.1, min_noise=0.3, critic_lambda=0.5,
                   stuck_diff=800, actor_clip=2.0, rate_cost=0.0) == paper.agent
    # its ablation and its control keep the robot, the action set and the re-draw rule
    for algo in ("q-elm", "random-search"):
        cfg = C.for_algo(real, algo)
        assert cfg.env == "nxtway" and cfg.agent.force_levels == levels
        assert cfg.agent.keep_after == 1000 and cfg.agent.commit_after == 1000
    # listed test robots scale the robot, so they are allowed on both robots
    C.validate(replace(real, protocol=replace(real.protocol, test_robots=(1.0, 1.0, 0.7, 1.0))))


def test_tuple_overrides_take_commas_with_or_without_brackets():
    for text in ("0.1,1,2,1", "(0.1, 1, 2, 1)", "[0.1,1,2,1]"):
        cfg = C.with_overrides(C.preset("paper"), {"agent.actor_obs_scale": text})
        assert cfg.agent.actor_obs_scale == (0.1, 1.0, 2.0, 1.0)
    assert C.with_overrides(C.preset("paper"), {"agent.actor_obs_scale": ""}
                            ).agent.actor_obs_scale == ()
    with pytest.raises(C.ConfigError, match="agent.obs_scale must be numbers separated by "
                                            "commas"):
        C.with_overrides(C.preset("paper"), {"agent.obs_scale": "0.1;1;1;1"})


def test_a_stored_config_without_a_later_field_reads_as_the_code_behaved_then():
    """``actor_deadband`` came with the default 0.1; a config stored before it (no such
    field) was trained without a deadband, and reads back as 0, so that a resumed sweep
    goes on as it began (benchmarks.sweep.same_config)."""
    from benchmarks.sweep import same_config

    paper = C.preset("paper")
    assert paper.agent.actor_deadband == 0.1
    stored = C.to_dict(paper)
    old = {**stored, "agent": {k: v for k, v in stored["agent"].items()
                               if k != "actor_deadband"}}
    assert C.from_dict(old).agent.actor_deadband == 0.0
    assert C.from_dict(stored).agent.actor_deadband == 0.1
    assert not same_config(old, paper)
    assert same_config(old, replace(paper, agent=replace(paper.agent, actor_deadband=0.0)))
    # critic_lambda came later with the preset's 0.5: before it, one-step LSTD
    assert paper.agent.critic_lambda == 0.5
    old = {**stored, "agent": {k: v for k, v in stored["agent"].items()
                               if k != "critic_lambda"}}
    assert C.from_dict(old).agent.critic_lambda == 0.0
    assert C.from_dict(stored).agent.critic_lambda == 0.5


def test_listed_test_robots_are_validated_and_round_trip():
    paper = C.preset("paper")
    cfg = C.with_overrides(paper, {"protocol.test_robots": "1,1,0.7,1,1,0.7,1,1.3"})
    assert cfg.protocol.test_robots == (1.0, 1.0, 0.7, 1.0, 1.0, 0.7, 1.0, 1.3)
    C.validate(cfg)
    assert C.from_dict(json.loads(json.dumps(C.to_dict(cfg)))) == cfg  # lists back to tuples
    for text, match in (("1,1,0.7", "4 factors"), (",".join(["1"] * 68), "at most 16"),
                        ("1,1,0.05,1", r"test_robots\[2\]"),
                        ("1,1,20,1", r"test_robots\[2\]")):
        with pytest.raises(C.ConfigError, match=match):
            C.validate(C.with_overrides(paper, {"protocol.test_robots": text}))
    with pytest.raises(C.ConfigError, match="test_trials >= 1"):
        C.validate(C.with_overrides(paper, {"protocol.test_robots": "1,1,0.7,1",
                                            "protocol.test_trials": "0"}))
    with pytest.raises(C.ConfigError, match="protocol.test_robots must be empty unless env"):
        C.validate(C.with_overrides(replace(paper, env="cartpole"),
                                    {"protocol.test_robots": "1,1,0.7,1"}))


def test_robust_preset_is_the_paper_learner_with_an_acceptance_test():
    robust, paper = C.validate(C.preset("robust")), C.preset("paper")
    assert (robust.algo, robust.env) == (paper.algo, paper.env)
    # the paper preset's learner with the study's fewest-falls changes, and nothing else
    assert robust.agent == replace(paper.agent, **C.ROBUST_AGENT)
    assert robust.agent != paper.agent
    from benchmarks.study import _FEWEST_FALLS

    assert C.validate(C.with_overrides(paper, _FEWEST_FALLS)).agent == robust.agent
    assert robust.protocol.test_trials == 4
    robots = [robust.protocol.test_robots[i:i + 4] for i in range(0, 16, 4)]
    # the robot itself, then R -30 %, L -30 %, friction +30 % (m, L, R, friction)
    assert robots == [(1, 1, 1, 1), (1, 1, 0.7, 1), (1, 0.7, 1, 1), (1, 1, 1, 1.3)]
    assert robust.protocol.test_program == "frozen"
    assert replace(robust.protocol, test_trials=1, test_robots=(),
                   test_program="learning") == paper.protocol
    # its ablation and its control are tested the same way
    for algo in ("q-elm", "random-search", "im-elm-ac-grad"):
        assert C.for_algo(robust, algo).protocol == robust.protocol


def _schema_1(cfg, agent=(), protocol=()):
    """``cfg`` stored as a schema-1 release wrote it: no ``schema`` key, and every field
    schema 2 removed at its old default, then ``agent`` / ``protocol`` on top."""
    from imqelm_jax import imqelm

    d = C.to_dict(cfg)
    del d["schema"]
    d["agent"].update({k: old for k, (_, old) in imqelm.IMQELMConfig.REMOVED.items()})
    d["agent"].update(dict(agent))
    d["protocol"].update({k: old for k, (_, old) in C.PROTOCOL_REMOVED.items()})
    d["protocol"].update(dict(protocol))
    return json.loads(json.dumps(d))


def test_to_dict_writes_the_schema_and_reads_it_back():
    paper = C.preset("paper")
    d = json.loads(json.dumps(C.to_dict(paper)))
    assert d["schema"] == C.SCHEMA == 2
    assert C.from_dict(d) == paper
    with pytest.raises(C.ConfigError, match="config schema must be an integer in"):
        C.from_dict({**d, "schema": C.SCHEMA + 1})


@pytest.mark.parametrize("preset", ["paper", "realistic", "robust"])
def test_an_older_schemas_config_with_removed_fields_at_their_defaults_loads(preset):
    cfg = C.preset(preset)
    old = _schema_1(cfg)
    assert "x_cost" in old["agent"] and "train_push" in old["protocol"]
    assert C.from_dict(old) == cfg
    # ABSENT_AS still applies to an older config that lacks a later field
    del old["agent"]["commit_after"]
    assert C.from_dict(old).agent.commit_after == 0


@pytest.mark.parametrize("section,name,value", [
    ("agent", "x_cost", 0.3), ("agent", "solver", "window"), ("agent", "noise_hold", 4),
    ("agent", "actor_zero_bias", False), ("agent", "redraw_nets", "actor"),
    ("protocol", "train_push", 0.01), ("protocol", "randomise_params", 0.3),
])
def test_an_older_schemas_config_with_a_removed_field_in_use_is_refused(section, name,
                                                                        value):
    old = _schema_1(C.preset("paper"), **{section: {name: value}})
    with pytest.raises(C.ConfigError) as e:
        C.from_dict(old)
    msg = str(e.value)
    assert msg.startswith(f"{section}.{name} = {value!r}: this option was removed in "
                          "schema 2") and "\n" not in msg
    # today's schema has no such field at all
    with pytest.raises(C.ConfigError, match="unknown"):
        C.from_dict({**old, "schema": 2})


def test_realistic_robust_preset_is_the_realistic_learner_with_force_and_a_test():
    rr = C.validate(C.preset("realistic-robust"))
    real = C.preset("realistic")
    assert rr.env == "nxtway" and rr.algo == "im-q-elm"
    levels = rr.agent.force_levels
    assert len(levels) == 41 and max(levels) == 0.5 and min(levels) == -0.5
    assert (rr.agent.actor_clip, rr.agent.min_noise, rr.agent.actor_init) == (0.5, 0.25, 0.5)
    assert replace(rr.agent, force_levels=real.agent.force_levels, min_noise=0.1,
                   actor_clip=real.agent.actor_clip, actor_init=1.0) == real.agent
    assert rr.protocol.test_trials == 5 and rr.protocol.test_program == "frozen"
    robots = [rr.protocol.test_robots[i:i + 4] for i in range(0, 20, 4)]
    assert robots[0] == (1.0, 1.0, 1.0, 1.0) and len(robots) == 5

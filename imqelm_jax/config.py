"""Every knob of the agent and the protocol, with validation and named presets.

This is the one place that says what a valid value is: :func:`validate` raises
:class:`ConfigError` naming the field and its allowed range. Configs are frozen (hashable)
dataclasses, so jit can treat them as static.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields, replace
from typing import Any

from imqelm_jax.checks import ConfigError, check_choice, check_int, check_number
from imqelm_jax.imqelm_config import IMQELMConfig


@dataclass(frozen=True)
class ProtocolConfig:
    """§4.1's protocol: trials until 15000 consecutive steps or 200 failures."""

    success_steps: int = 15000
    max_failures: int = 200
    # hard cap on a run's steps, so a run that keeps almost succeeding still ends
    max_steps: int = 3_000_000
    chunk_steps: int = 4096  # steps per jit call (progress and checkpoint granularity)
    trace_steps: int = 3000  # first steps of training and of each trial kept for figures
    # balance time: the time after which |theta| stays inside this band for the rest of
    # the successful trial (see docs/algorithm.md)
    settle_band: float = 0.025
    # the success test (0 is §4.1's criterion as written, 1 the paper and
    # realistic presets'): a training trial of success_steps is followed by this many
    # test trials of success_steps with the controller frozen, each from a fresh initial
    # state; the run succeeds when all of them balance, and a test trial that falls is a
    # fall of the run (training resumes). A trial the learner survived while it kept
    # learning is not yet a controller: without the test, 6 % of fresh nominal trials
    # of the paper preset's successful controllers fell, 22 % on nxtway
    # (docs/robustness.md)
    test_trials: int = 0
    # ... on the robots listed here (robot only): four factors (body mass, axle-to-CoM
    # distance, wheel radius, friction; envs.twip.scaled_params) per robot, flat, test trial
    # j on robot j mod (the number of robots); () the training robot. An acceptance test
    # at the tolerances a built robot is to meet (say its wheel radius -30 %), which a
    # controller then has balanced once before it counts as learned (docs/robustness.md)
    test_robots: tuple[float, ...] = ()
    # which program steps the test trials: "learning", the learning program (the learning
    # update computed and dropped: a test step costs a learning step); "frozen", a program
    # of their own with the greedy force and no update (about 12 times cheaper a step),
    # the runs sorted between the two after every chunk (runner.run_batch). Each is a
    # function of the run's key and config alone; the two differ in rare runs, because
    # the two programs round the action ELM's output differently in its last bit, which
    # turns the greedy force at a level's midpoint (docs/performance.md).
    # "frozen" needs a learner that does nothing at a block's end (config.validate says).
    # With agent.commit_after (the paper preset's 5000) "frozen" also steps the rest of a
    # training trial past the commit, which neither explores nor learns (protocol.
    # frozen_now). Not the paper preset's: at its 256 seeds the runs' waits at the
    # programs' switches and the sorting cost what the cheaper steps save
    # (docs/performance.md)
    test_program: str = "learning"


#: the most robots ``protocol.test_robots`` may list
MAX_TEST_ROBOTS = 16

#: protocol fields that act on the robot's parameters: empty unless env is a robot
ROBOT_ONLY = ("test_robots",)


@dataclass(frozen=True)
class Config:
    env: str = "twip"
    algo: str = "im-q-elm"
    # the learner's config (its class the registry's for ``algo``); default the paper's
    agent: Any = field(default_factory=IMQELMConfig)
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    # overrides of the env's default params, as (name, value) pairs (hashable)
    env_overrides: tuple[tuple[str, float], ...] = ()


# ---------------------------------------------------------------- validation

def validate_protocol(c: ProtocolConfig, prefix: str = "protocol.") -> ProtocolConfig:
    p = prefix
    check_int(p + "success_steps", c.success_steps, 1, 10_000_000)
    check_int(p + "max_failures", c.max_failures, 0, 100_000)
    check_int(p + "max_steps", c.max_steps, 1, 1_000_000_000)
    check_int(p + "chunk_steps", c.chunk_steps, 1, 10_000_000)
    check_int(p + "trace_steps", c.trace_steps, 1, 100_000)
    check_number(p + "settle_band", c.settle_band, 0.0, 10.0, lo_open=True)
    check_int(p + "test_trials", c.test_trials, 0, 100)
    if (not isinstance(c.test_robots, tuple) or len(c.test_robots) % 4
            or len(c.test_robots) > 4 * MAX_TEST_ROBOTS):
        raise ConfigError(f"{p}test_robots must be a tuple of 4 factors (m, L, R, friction) "
                          f"per robot, at most {MAX_TEST_ROBOTS} robots, got "
                          f"{c.test_robots!r}")
    for i, f in enumerate(c.test_robots):
        check_number(f"{p}test_robots[{i}]", f, 0.1, 10.0)
    if c.test_robots and not c.test_trials:
        raise ConfigError(f"{p}test_robots needs {p}test_trials >= 1 (the robots are the "
                          f"test trials'), got test_trials {c.test_trials}")
    check_choice(p + "test_program", c.test_program, ("learning", "frozen"))
    return c


def validate(cfg: Config) -> Config:
    from envs import names as env_names  # local: keep config importable without envs
    from imqelm_jax import algorithms

    check_choice("env", cfg.env, env_names())
    # before the registry lookup, which would raise TypeError for an unhashable value
    check_choice("algo", cfg.algo, algorithms.names())
    alg = algorithms.get(cfg.algo)
    if not isinstance(cfg.agent, alg.config_cls):
        raise ConfigError(f"agent config for {cfg.algo} must be {alg.config_cls.__name__}, "
                          f"got {type(cfg.agent).__name__}")
    alg.validate(cfg.agent)
    if not isinstance(cfg.protocol, ProtocolConfig):
        raise ConfigError(f"protocol must be a ProtocolConfig, got {type(cfg.protocol).__name__}")
    validate_protocol(cfg.protocol)
    if cfg.env not in ("twip", "nxtway"):
        if cfg.protocol.test_robots:
            raise ConfigError("protocol.test_robots must be empty unless env is a robot "
                              "(twip, nxtway: it scales the robot's parameters); "
                              f"got env {cfg.env!r}")
    if cfg.protocol.test_program == "frozen":
        p, why = cfg.protocol, None
        if not p.test_trials:
            why = "needs protocol.test_trials >= 1"
        elif p.trace_steps > p.success_steps:
            why = (f"needs protocol.trace_steps <= protocol.success_steps (the training trace "
                   f"holds no test step), got {p.trace_steps} > {p.success_steps}")
        elif alg.learner.works_at_block_end(cfg.agent):
            why = (f"needs a learner that does nothing at a block's end ({cfg.algo} with "
                   "this agent config stores, solves or begins chunks)")
        if why:
            raise ConfigError(f"protocol.test_program 'frozen' {why}")
    if cfg.agent.solve_every > cfg.protocol.chunk_steps or (
        cfg.protocol.chunk_steps % cfg.agent.solve_every
    ):
        raise ConfigError(
            "protocol.chunk_steps must be a multiple of agent.solve_every "
            f"(got {cfg.protocol.chunk_steps} and {cfg.agent.solve_every})"
        )
    return cfg


#: env parameters that must be strictly positive, with an upper bound; any other parameter
#: must be finite and >= 0 (frictions, reset half-widths, inertias of optional parts)
_ENV_POSITIVE = {
    "dt": 1.0, "max_force": 1e4, "theta_threshold": 3.2, "x_threshold": math.inf,
    "reward_band": 3.2, "m": 1e4, "m_w": 1e4, "R": 10.0, "L": 10.0, "f": 10.0,
    "g": 100.0, "gravity": 100.0, "masscart": 1e4, "masspole": 1e4, "length": 100.0,
    "J_theta": 1e4, "J_phi": 1e4, "J_w": 1e4,
}

#: ... and those with a lower bound above 0: a sampling time under a microsecond makes any
#: evaluation horizon an astronomical number of steps (a denormal one, an infinite one)
ENV_MIN = {"dt": 1e-6}


def env_param_names(env: str) -> set[str]:
    """The parameters of ``env`` that can be overridden: the static ones (``substeps``, a
    field with ``pytree_node=False``) change the compiled step, not a value in it."""
    import envs

    params = envs.make(env).default_params()
    return {f.name for f in fields(params) if f.metadata.get("pytree_node", True)}


def validate_env_overrides(env: str, overrides, known) -> None:
    """Each (name, value) must name a parameter of ``env`` and lie in its range."""
    if not isinstance(overrides, tuple):
        raise ConfigError(f"env_overrides must be a tuple of (name, value) pairs, "
                          f"got {overrides!r}")
    for item in overrides:
        if not (isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], str)):
            raise ConfigError(f"env_overrides must hold (name, value) pairs, got {item!r}")
    for name, value in overrides:
        if name not in known:
            raise ConfigError(f"unknown {env} parameter {name!r}; known: "
                              f"{', '.join(sorted(known))}")
        if name in ENV_MIN:
            check_number(f"env.{name}", value, ENV_MIN[name], _ENV_POSITIVE[name])
        elif name in _ENV_POSITIVE:
            check_number(f"env.{name}", value, 0.0, _ENV_POSITIVE[name], lo_open=True)
        else:
            check_number(f"env.{name}", value, 0.0, 1e6)


# ---------------------------------------------------------------- presets and algorithms

def algo_names() -> tuple[str, ...]:
    from imqelm_jax import algorithms

    return algorithms.names()


def for_algo(cfg: Config, algo: str) -> Config:
    """The same config for another algorithm: ``q-elm`` is IM-Q-ELM with intrinsic
    motivation switched off (the paper's plain-RL ablation), not a second implementation;
    a baseline gets its own default config."""
    from imqelm_jax import algorithms

    alg = algorithms.get(algo)
    return replace(cfg, algo=algo, agent=alg.adapt(cfg.agent))


def _paper() -> Config:
    """The paper's learner: IM-Q-ELM with both ELMs solved in closed form
    (:mod:`imqelm_jax.imqelm`, its defaults; ``docs/algorithm.md``)."""
    return Config(algo="im-q-elm", agent=IMQELMConfig(), protocol=_TESTED)


def _grad_ac() -> Config:
    """The gradient actor-critic reading ``im-elm-ac-grad`` (Si & Wang's rule on frozen
    random hidden layers; see ``algorithms.paper_elm_ac``)."""
    from imqelm_jax import algorithms

    return Config(algo="im-elm-ac-grad", agent=algorithms.paper_elm_ac())


def _realistic() -> Config:
    """The paper's learner on the robot as it is built: env ``nxtway``
    (:func:`envs.twip.realistic_params`: voltage-driven motors with back-EMF, the NXT's
    sensors, starts within +-0.15 rad), the closed-form IM-Q-ELM with the changes measured
    for it (docs/ablations.md, "The robot as built"):

    * 21 force levels over +-25 % of the battery-limited force (+-4.7 N) instead of
      bang-bang at the limit (19 N), which no controller survives with these sensors (a
      bang-bang LQR sign: 0 of 256 trials);
    * the action ELM's target a* clipped to +-0.45 (``actor_clip``; the paper preset's 2
      is eight of these levels' widths beyond the last): the fitted u(s) then crosses the
      level set over a wider band of states, and the controller stops switching between
      the limits at every step (256 seeds: RMS theta_dot 0.862 -> 0.187 rad/s, RMS force
      change 7.01 -> 1.01 N a step, median falls 19 -> 42);
    * the reward less 0.5 theta_dot'^2 (``rate_cost``): with the clip alone 98.4 % of runs
      succeed after a median of 54.5 falls, with it 99.6 % after 42;
    * the ELMs of a trial that reached 1000 steps kept, so that a stall restores them once
      before a fresh draw (``keep_after``), and once a trial has lasted 1000 steps neither
      exploration noise nor update until it ends (``commit_after``);
    * no deadband on F (the paper preset's 0.1 is four of these levels wide), the noise
      floor 0.1 (the paper preset's 0.3 is more than this force range), the one-step
      LSTD and the stall window of 200 (LSTD(lambda) 0.5 and 800 were worse here)."""
    levels = tuple(round(0.025 * i, 3) for i in range(-10, 11))
    return Config(algo="im-q-elm", env="nxtway",
                  agent=IMQELMConfig(force_levels=levels, keep_after=1000,
                                     commit_after=1000, actor_deadband=0.0, min_noise=0.1,
                                     critic_lambda=0.0, stuck_diff=200, actor_clip=0.45,
                                     rate_cost=0.5),
                  protocol=_TESTED)


#: the tolerance corners of the robot as built that a controller with the realistic
#: preset's +-4.7 N could not catch from the widest starts (docs/robustness.md): the
#: robot itself, then the body mass +30 %, the axle-to-CoM distance -30 %, the wheel
#: radius -30 %, the friction +30 % (m, L, R, friction factors)
NXTWAY_ACCEPTANCE_ROBOTS = (1.0, 1.0, 1.0, 1.0, 1.3, 1.0, 1.0, 1.0, 1.0, 0.7, 1.0, 1.0,
                            1.0, 1.0, 0.7, 1.0, 1.0, 1.0, 1.0, 1.3)


def _realistic_robust() -> Config:
    """The realistic preset's learner accepted as a controller only after, frozen, it
    balances a 15000-step test trial on the robot and on each of four robots at the
    tolerances (:data:`NXTWAY_ACCEPTANCE_ROBOTS`, ``test_trials`` 5, in the frozen
    program), with the force range it needs there: 41 levels over +-50 % of the
    battery-limited force (+-9.5 N; with +-4.7 N even the LQR cannot catch the widest
    starts on those robots) and the target clipped at +-0.5; with that range, a noise
    floor of 0.25 and the action ELM's initial weights in U[-0.5, 0.5] (a first draw that
    pushes at +-9.5 N falls before it learns: 256 seeds, 37.1 % of runs accepted with the
    realistic preset's 0.1 and 1, 55.9 % with these). Its accepted controllers meet most
    of the robot's deployment targets; fewer runs reach one within 200 falls
    (docs/results.md)."""
    base = _realistic()
    levels = tuple(round(0.025 * i, 3) for i in range(-20, 21))
    return replace(base, agent=replace(base.agent, force_levels=levels, actor_clip=0.5,
                                       min_noise=0.25, actor_init=0.5),
                   protocol=ProtocolConfig(test_trials=5, test_robots=NXTWAY_ACCEPTANCE_ROBOTS,
                                           test_program="frozen"))


#: §4.1's protocol with one frozen test trial after the training trial that succeeds
#: (``test_trials``): a success is a controller that balances a trial it did not learn in
_TESTED = ProtocolConfig(test_trials=1)

#: the tolerance corners of the robustness table that the paper preset's controllers
#: balanced least often (docs/robustness.md): the robot itself, then the wheel radius
#: -30 %, the axle-to-CoM distance -30 %, the friction +30 % (m, L, R, friction factors)
ACCEPTANCE_ROBOTS = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.7, 1.0, 1.0, 0.7, 1.0, 1.0,
                     1.0, 1.0, 1.0, 1.3)


def _robust() -> Config:
    """The paper's learner, accepted as a controller only after, frozen, it balances a
    15000-step test trial on the robot and on each of three robots at the tolerances
    (``protocol.test_robots`` = :data:`ACCEPTANCE_ROBOTS`, ``test_trials`` 4): a test
    trial that falls is a fall of the run and training resumes, as with the paper
    preset's one test (measured in docs/robustness.md). The learner trains on the
    nominal robot only; it is the paper preset's with :data:`ROBUST_AGENT`'s changes
    (with the test they cost no robustness target, and they take the median falls from
    19 to 15.5 on the default seeds and the held-out success over 99 %; with the one-step
    LSTD). Its test trials, two thirds of a run's steps, are stepped by their own program
    (``test_program`` "frozen": 1.4 times faster, docs/performance.md)."""
    return Config(algo="im-q-elm", agent=IMQELMConfig(**ROBUST_AGENT),
                  protocol=ProtocolConfig(test_trials=4, test_robots=ACCEPTANCE_ROBOTS,
                                          test_program="frozen"))


#: the robust preset's changes to the paper preset's learner: the study's four one-knob
#: changes with the fewest falls (``benchmarks.study`` "paper-fewest-falls"):
#: a re-draw when the last 2 trials lie within 800 steps (not 200), the evaluation ELM's x
#: scaled by 10 m (nearly blind to it), the action ELM's output weights drawn from
#: U[-0.3, 0.3], a* = u + 2 F. Under the paper preset they cost frozen robustness
#: (docs/ablations.md); under the acceptance test the fragile controllers are refused, and
#: on 1024 held-out seeds every robustness target held (docs/robustness.md). The paper
#: preset has the stall window of 800 and LSTD(lambda) 0.5; the robust preset keeps the
#: one-step LSTD it was measured with (with lambda 0.5 its median falls went from 15.5 to
#: 21 on the default seeds, docs/robustness.md); the paper preset stops exploring a trial
#: after 5000 steps, and the robust preset keeps exploring throughout as it was measured
ROBUST_AGENT = dict(stuck_diff=800, obs_scale=(0.025, 0.25, 10.0, 0.25), actor_init=0.3,
                    actor_step=2.0, critic_lambda=0.0, commit_after=0)


#: name -> a function building the preset (the algorithms' configs live in modules that
#: import this one, so presets are built on demand)
PRESETS: dict[str, Any] = {
    "paper": _paper,
    "grad-ac": _grad_ac,
    "realistic": _realistic,
    "realistic-robust": _realistic_robust,
    "robust": _robust,
}


def preset(name: str) -> Config:
    """The named preset (``paper``: the headline, the closed-form IM-Q-ELM; ``grad-ac``:
    the gradient actor-critic reading;
    ``realistic``: the paper's learner on the realistic robot ``nxtway``;
    ``realistic-robust``: that with an acceptance test at the built robot's tolerances;
    ``robust``: the paper's learner with an acceptance test at the robot's tolerances)."""
    check_choice("preset", name, tuple(PRESETS))
    return PRESETS[name]()


def with_overrides(cfg: Config, overrides: dict[str, Any]) -> Config:
    """Applies ``{"agent.xi": 0.2, "protocol.max_failures": 50, ...}`` with type checks;
    unknown names raise ConfigError listing the known ones."""
    agent, protocol, top = {}, {}, {}
    known_agent = {f.name: f for f in fields(type(cfg.agent))}
    known_proto = {f.name: f for f in fields(ProtocolConfig)}
    for key, value in overrides.items():
        section, _, name = key.rpartition(".")
        table = {"agent": (known_agent, agent), "protocol": (known_proto, protocol)}.get(section)
        if table is None:
            raise ConfigError(f"unknown config field {key!r}: use agent.<name> or protocol.<name>")
        known, out = table
        if name not in known:
            raise ConfigError(f"unknown config field {key!r}; known: "
                              + ", ".join(f"{section}.{n}" for n in known))
        out[name] = _coerce(key, value, getattr(getattr(cfg, section), name))
    return replace(cfg, agent=replace(cfg.agent, **agent),
                   protocol=replace(cfg.protocol, **protocol), **top)


def _coerce(key: str, value: Any, like: Any) -> Any:
    if not isinstance(value, str):
        return value
    try:
        if isinstance(like, bool):
            if value.lower() in ("1", "true", "yes", "on"):
                return True
            if value.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if isinstance(like, int):
            return int(value)
        if isinstance(like, float):
            return float(value)
        if isinstance(like, tuple):  # "" is the empty tuple; (...) and [...] are accepted
            text = value.strip().removeprefix("(").removesuffix(")")
            text = text.removeprefix("[").removesuffix("]").strip()
            return tuple(float(v) for v in text.split(",")) if text else ()
    except ValueError:
        if isinstance(like, tuple):
            raise ConfigError(f"{key} must be numbers separated by commas (e.g. "
                              f"{','.join(str(v) for v in like) or '0.1,1'}), got {value!r}"
                              ) from None
        raise ConfigError(f"{key} must be a {type(like).__name__}, got {value!r}") from None
    return value


#: the layout of a stored config, written by :func:`to_dict` as ``"schema"``; a stored
#: config without it is schema 1. 2: the fields of experiments not kept removed
#: (``IMQELMConfig.REMOVED``, :data:`PROTOCOL_REMOVED`)
SCHEMA = 2

#: protocol fields an older schema had -> (the schema that removed it, its old default)
PROTOCOL_REMOVED = {
    "randomise_params": (2, 0.0), "test_randomise": (2, 0.0),
    "train_noise_theta": (2, 0.0), "train_noise_theta_dot": (2, 0.0),
    "train_push": (2, 0.0), "train_push_interval": (2, 500),
}


def to_dict(cfg: Config) -> dict:
    return {"schema": SCHEMA, **dataclasses.asdict(cfg)}


def _without_removed(section: str, stored: dict, removed: dict, schema: int) -> dict:
    """A stored section's fields less those a later schema removed: dropped where at the
    old default (the code then behaved as it does now), else refused with one line."""
    out = {}
    for name, value in stored.items():
        gone = removed.get(name)
        if gone is None or gone[0] <= schema:
            out[name] = value
            continue
        old = gone[1]
        # True is not 1 here, nor 1 True: a bool field's default is a bool
        same = (value is old if isinstance(value, bool) or isinstance(old, bool)
                else value == old)
        if not same:
            raise ConfigError(f"{section}.{name} = {value!r}: this option was removed in "
                              f"schema {gone[0]} (an experiment not kept); re-run with a "
                              "release before it")
    return out


#: learners an earlier release had and this one does not: a results file, checkpoint or
#: export of one is refused with the release that retired it
RETIRED = {"im-q-discrete": "0.2.0", "q-discrete": "0.2.0"}
RETIRED_WHAT = "the discrete-action Q reading"
#: fields only the retired reading's config had: a file of release 0.1.0's first layout,
#: where that reading was still named ``im-q-elm`` / ``q-elm``, holds them
_RETIRED_FIELDS = frozenset({"temperature", "temperature_decay", "min_temperature",
                             "replay_size", "solver_iters"})

#: names an earlier release gave to learners that now have other names: a results file,
#: checkpoint or export made before the rename is refused with the new name
RENAMED = {"im-elm-ac": "im-elm-ac-grad", "elm-ac": "elm-ac-grad"}


def _tuples(fields_: dict) -> dict:
    """A stored config's fields with JSON's lists back as the tuples the config holds."""
    return {k: tuple(v) if isinstance(v, list) else v for k, v in fields_.items()}


def from_dict(d: dict) -> Config:
    """The config ``to_dict`` wrote, of this schema or an older one (a field a later
    schema removed is dropped where at its old default, refused with one line naming it
    elsewhere). Raises ConfigError, one line, for a config of a learner this release no
    longer has (:data:`RETIRED`)."""
    from imqelm_jax import algorithms

    algo = d["algo"]
    if algo in RETIRED and algo not in algorithms.names():
        raise ConfigError(f"algorithm {algo!r} ({RETIRED_WHAT}) was retired in release "
                          f"{RETIRED[algo]}; read this file with a release before it")
    if algo in RENAMED and algo not in algorithms.names():
        raise ConfigError(f"algorithm {algo!r} was renamed {RENAMED[algo]!r}; this file was "
                          "written before the rename: re-run it, or read it with a release "
                          "from before the rename")
    schema = d.get("schema", 1)
    if isinstance(schema, bool) or not isinstance(schema, int) or not 1 <= schema <= SCHEMA:
        raise ConfigError(f"config schema must be an integer in [1, {SCHEMA}] (this release's "
                          f"and older), got {schema!r}: written by a newer release?")
    alg = algorithms.get(algo)
    cls = alg.config_cls
    known = {f.name for f in fields(cls)}
    if (set(d["agent"]) - known) & _RETIRED_FIELDS:
        raise ConfigError(f"this file's {algo!r} is {RETIRED_WHAT} (written before "
                          f"{algo!r} became the closed-form IM-Q-ELM), retired in "
                          f"release {RETIRED['im-q-discrete']}; read it with a release "
                          "before it")
    agent_fields = _without_removed("agent", d["agent"], getattr(cls, "REMOVED", {}), schema)
    if not set(agent_fields) <= known:
        raise ConfigError(f"agent config of {algo!r} has unknown fields "
                          f"{', '.join(sorted(set(agent_fields) - known))}")
    # a field the stored config lacks takes the value the code had before the field existed
    # where that is not today's default (the class's ABSENT_AS), else today's default
    stored = {**getattr(cls, "ABSENT_AS", {}), **agent_fields}
    agent = cls(**_tuples(stored))
    proto_fields = _without_removed("protocol", d["protocol"], PROTOCOL_REMOVED, schema)
    unknown = set(proto_fields) - {f.name for f in fields(ProtocolConfig)}
    if unknown:
        raise ConfigError(f"protocol config has unknown fields {', '.join(sorted(unknown))}")
    protocol = ProtocolConfig(**_tuples(proto_fields))
    return Config(env=d["env"], algo=d["algo"], agent=agent, protocol=protocol,
                  env_overrides=tuple(tuple(p) for p in d.get("env_overrides", ())))

"""Run configurations: named TOML files shipped in the package, files, and overrides.

A configuration has these parts::

    seeds = [0, 1]            # trained together, vmapped in one compiled program
    agent = "ppo"             # a name of wavefront_rl.agents.AGENTS (default "ppo"; docs/agents.md)
    [env]                     # any field of wavefront_rl.env.params.EnvParams
    snr = 100.0
    [ppo]                     # PPO: any field of wavefront_rl.agents.ppo.PPOConfig
    total_timesteps = 10_000_000
    [offpolicy]               # TD3 / SAC / NAF: any field of wavefront_rl.agents.offpolicy.OffPolicyConfig

Each agent names its section (:attr:`wavefront_rl.agents.Agent.section`). Only the agent's own
section is used: a file's ``[ppo]`` section is ignored by a ``td3`` run
(the shipped configurations describe the environment, and PPO's hyperparameters, for PPO), and
the other way round; an *override* of the other agent's section is an error.

Overrides are ``key=value`` strings; ``key`` is a field name of ``[env]`` or of the agent's
section, or ``env.key`` / ``ppo.key`` / ``offpolicy.key``, and ``value`` is read as TOML
(``snr=none`` or ``snr=None`` means noise-free). ``mismatch.X=...`` and ``dm_errors.X=...`` set
one field of the ``[env.mismatch]`` or ``[env.dm_errors]`` table (``dm_errors.gain_rms=0.1``,
``dm_errors.dead=[3, 17]``, ``dm_errors.stuck=[[5, 200.0]]``, ``dm_errors.shift_pitch=[0.25, 0]``).
"""

from __future__ import annotations

import dataclasses
import functools
import tomllib
import typing
from importlib import resources
from pathlib import Path
from typing import Any

import tomli_w

from .. import agents
from ..env.params import DM_FIELDS, EnvParams
from ..optics.dm import MirrorErrors

ENV_FIELDS = EnvParams.field_names()


def _float_fields(cls) -> frozenset[str]:
    """Fields annotated ``float`` or ``Optional[float]``: an integer written there (``snr = 30``)
    is read as a float, so that ``30`` and ``30.0`` give the same run."""
    out = set()
    for name, hint in typing.get_type_hints(cls).items():
        args = typing.get_args(hint)
        if hint is float or (float in args and int not in args):
            out.add(name)
    return frozenset(out)


def _tuple_fields(cls) -> tuple[str, ...]:
    """Fields annotated as tuples (of integers: TOML lists)."""
    return tuple(name for name, hint in typing.get_type_hints(cls).items()
                 if typing.get_origin(hint) is tuple)


@functools.cache
def _field_tables() -> dict[str, dict]:
    """The fields of every section, built when first needed: they come from the agents'
    ``Config`` classes, whose modules (flax, optax) importing this module must not load."""
    # the agent whose hyperparameters each section holds (the first agent naming it)
    by_section = {a.section: a for a in reversed(list(agents.AGENTS.values()))}
    return {
        "section_fields": {"env": ENV_FIELDS,
                           **{sec: a.config_fields for sec, a in by_section.items()}},
        "float_fields": {"env": _float_fields(EnvParams),
                         **{sec: _float_fields(a.config_class) for sec, a in by_section.items()}},
        # fields holding tuples of integers (TOML lists)
        "tuple_fields": {sec: _tuple_fields(a.config_class) for sec, a in by_section.items()},
    }


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the problem in one line."""


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """A fully resolved run: seeds, environment, agent and its hyperparameters.

    ``agent`` is an :class:`~wavefront_rl.agents.Agent` of :data:`wavefront_rl.agents.AGENTS`
    (given by its name, it is looked up; a file holds its name); ``algo`` holds its
    hyperparameters (its ``Config``; default: the agent's defaults).
    """

    seeds: tuple[int, ...]
    env: EnvParams
    agent: agents.Agent = agents.DEFAULT_AGENT
    algo: Any = None

    def __post_init__(self):
        if isinstance(self.agent, str):
            object.__setattr__(self, "agent", agents.get(self.agent))
        if self.algo is None:
            object.__setattr__(self, "algo", self.agent.make_config())

    def to_dict(self) -> dict[str, Any]:
        # TOML has no null: an absent optional value is written as the string "none"
        env = {k: ("none" if v is None else v) for k, v in dataclasses.asdict(self.env).items()}
        if self.env.mismatch is None:  # the bench is the model: written as before it existed
            del env["mismatch"]
        else:  # a table, or a bank of benches as an array of tables
            table = lambda m: {k: (list(v) if isinstance(v, tuple) else v)
                               for k, v in m.items() if v is not None}
            mismatch = env["mismatch"]
            env["mismatch"] = ([table(m) for m in mismatch] if isinstance(mismatch, (list, tuple))
                               else table(mismatch))
        if self.env.dm_errors is None:  # the nominal mirror: written as before errors existed
            del env["dm_errors"]
        else:  # its fields that differ from their defaults (a new field keeps old fingerprints)
            default = MirrorErrors()
            lists = lambda v: [lists(x) for x in v] if isinstance(v, (list, tuple)) else v
            env["dm_errors"] = {k: lists(getattr(self.env.dm_errors, k))
                                for k in MirrorErrors.field_names()
                                if getattr(self.env.dm_errors, k) != getattr(default, k)}
        # the mirror's own fields only (the paper's mirror: none, as before the others existed)
        for k in ("dm",) + DM_FIELDS:
            if k not in self.env.mirror.config_fields:
                del env[k]
        # optional algorithm keys that are off (None) are left out, so that adding one keeps
        # the fingerprint of earlier runs
        agent = self.agent
        algo = {k: (list(v) if isinstance(v, tuple) else v)
                for k, v in dataclasses.asdict(self.algo).items()
                if v is not None and k not in agent.implied_fields}
        if agent.predates_agents:  # written as before agents were added: same fingerprints
            return {"seeds": list(self.seeds), "env": env, agent.section: algo}
        return {"seeds": list(self.seeds), "agent": agent.name, "env": env, agent.section: algo}

    def to_toml(self) -> str:
        header = ("# Fully resolved wavefront-rl run configuration (absent optional keys are None;\n"
                  "# action_scale_nm is the DM gain this run used, resolved when it was built).\n")
        return header + tomli_w.dumps(self.to_dict())


def named_configs() -> list[str]:
    """Names of the configurations shipped in the package."""
    files = resources.files("wavefront_rl") / "configs"
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def read_config_file(name_or_path: str) -> dict[str, Any]:
    """Raw dictionary of a named configuration or a ``.toml`` path."""
    path = Path(name_or_path)
    if name_or_path.endswith(".toml") or path.exists():
        if path.is_dir():
            raise ConfigError(f"config {name_or_path!r} is a directory, not a .toml file")
        if not path.is_file():
            raise ConfigError(f"config file {name_or_path!r} does not exist")
        text = path.read_text()
    else:
        if name_or_path not in named_configs():
            raise ConfigError(f"unknown config {name_or_path!r}; named configs: {', '.join(named_configs())}")
        text = (resources.files("wavefront_rl") / "configs" / f"{name_or_path}.toml").read_text()
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config {name_or_path!r} is not valid TOML: {e}") from None


def parse_override(item: str, agent: str = agents.DEFAULT_AGENT.name) -> tuple[str, str, Any]:
    """``"snr=30"`` -> ``("env", "snr", 30)``; raises :class:`ConfigError` naming the problem.

    A bare key is looked up in ``[env]``, then in the section of the hyperparameters of the
    agent named ``agent`` (an unknown name: the default agent's)."""
    if "=" not in item:
        raise ConfigError(f"override {item!r} must look like key=value")
    key, raw = (s.strip() for s in item.split("=", 1))
    own = agents.AGENTS.get(agent, agents.DEFAULT_AGENT).section
    section_fields = _field_tables()["section_fields"]
    section = None
    if key.startswith(("mismatch.", "env.mismatch.")):  # a field of the bench's errors
        return "env", "mismatch." + key.split("mismatch.", 1)[1], _toml_value(raw)
    if key.startswith(("dm_errors.", "env.dm_errors.")):  # a field of the bench mirror's errors
        field = key.split("dm_errors.", 1)[1]
        if field not in MirrorErrors.field_names():
            raise ConfigError(f"unknown parameter dm_errors.{field!s}; fields: "
                              f"{', '.join(MirrorErrors.field_names())}")
        return "env", "dm_errors." + field, _toml_value(raw)
    if "." in key:
        section, key = key.split(".", 1)
        if section not in section_fields:
            raise ConfigError(f"override section {section!r} must be one of "
                              f"{', '.join(section_fields)}")
        if section != "env" and section != own:
            raise ConfigError(f"[{section}] parameters do not apply to agent {agent!r} "
                              f"(its section is [{own}])")
    if section is None:
        section = "env" if key in ENV_FIELDS else own if key in section_fields[own] else None
    allowed = section_fields[section] if section else ()
    if section is None or key not in allowed:
        import difflib

        other = own if section == "env" else "env"
        if section is not None and key in section_fields[other]:
            raise ConfigError(f"{key!r} is a [{other}] parameter, not [{section}]: "
                              f"write {other}.{key}=... or just {key}=...")
        close = difflib.get_close_matches(key, ENV_FIELDS + section_fields[own], n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ConfigError(f"unknown parameter {key!r}{hint}")
    return section, key, _toml_value(raw)


def _toml_value(raw: str):
    """An override's value read as TOML (``none``: ``None``; a bare word: that string)."""
    if raw.lower() == "none":
        return None
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw  # a bare word: a string such as normalization=per_image


def resolve(raw: dict[str, Any], overrides: list[str] = (), seeds=None,
            total_steps: int | None = None, agent: str | None = None) -> RunConfig:
    """Build and validate a :class:`RunConfig` from a raw dictionary and command-line changes
    (``agent``: the agent to train, overriding the file's ``agent`` key)."""
    unknown = sorted(set(raw) - {"seeds", "agent", "env", *agents.sections()})
    if unknown:
        raise ConfigError(f"unknown config key(s) {unknown}; allowed: seeds, agent, [env], "
                          + ", ".join(f"[{s}]" for s in agents.sections()))
    agent = raw.get("agent", agents.DEFAULT_AGENT.name) if agent is None else agent
    if agent not in agents.AGENTS:
        raise ConfigError(f"agent must be one of {', '.join(agents.AGENTS)}, got {agent!r}")
    spec = agents.AGENTS[agent]
    own = spec.section
    tables = _field_tables()
    section_fields, float_fields, tuple_fields = (tables[k] for k in (
        "section_fields", "float_fields", "tuple_fields"))
    env = dict(raw.get("env", {}))
    algo = dict(raw.get(own, {}))
    for section, fields in (("env", env), (own, algo)):
        bad = sorted(set(fields) - set(section_fields[section]))
        if bad:
            raise ConfigError(f"unknown [{section}] parameter(s) {bad}")
    for item in overrides:
        section, key, value = parse_override(item, agent)
        if key.startswith("mismatch."):
            mismatch = env.get("mismatch")
            if isinstance(mismatch, list):
                raise ConfigError(f"--set {item}: the configuration's mismatch is a bank of "
                                  f"{len(mismatch)} benches; set a bank's fields in its file")
            env["mismatch"] = {**(mismatch if isinstance(mismatch, dict) else {}),
                               key.split(".", 1)[1]: value}
        elif key.startswith("dm_errors."):
            errors = env.get("dm_errors")
            env["dm_errors"] = {**(errors if isinstance(errors, dict) else {}),
                                key.split(".", 1)[1]: value}
        else:
            (env if section == "env" else algo)[key] = value
    # TOML has no null: "none" (any case) in either section means an absent optional value
    env, algo = ({k: (None if isinstance(v, str) and v.lower() == "none" else v) for k, v in d.items()}
                 for d in (env, algo))
    if total_steps is not None:
        algo["total_timesteps"] = total_steps
    for name in tuple_fields[own]:
        if name in algo:
            h = algo[name]
            if not isinstance(h, (list, tuple)) or not h or not all(
                    isinstance(x, int) and not isinstance(x, bool) and x >= 1 for x in h):
                raise ConfigError(f"{name} must be a non-empty list of integers >= 1, e.g. "
                                  f"[64, 64], got {h!r}")
            algo[name] = tuple(h)
    for section, d in (("env", env), (own, algo)):
        for k in float_fields[section]:
            if isinstance(d.get(k), int) and not isinstance(d.get(k), bool):
                d[k] = float(d[k])
    seeds = list(raw.get("seeds", [0]) if seeds is None else seeds)
    if not seeds or not all(isinstance(s, int) and s >= 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise ConfigError(f"seeds must be distinct non-negative integers, got {seeds}")
    try:
        env_params = EnvParams(**env)
        # The DM gain is part of the run, not something derived behind its back: a config that
        # leaves it to the aberration law (None) gets the number now, so that changing rms_nm
        # or psd_exponent later cannot silently change it, and config.toml shows it.
        if env_params.action_scale_nm is None:
            env_params = env_params.replace(action_scale_nm=env_params.resolved_action_scale_nm)
        return RunConfig(tuple(seeds), env_params, spec, spec.make_config(**algo))
    except (ValueError, TypeError) as e:
        raise ConfigError(str(e)) from None

"""Run configurations: named TOML files shipped in the package, files, and overrides.

A configuration has three parts::

    seeds = [0, 1]            # trained together, vmapped in one compiled program
    [env]                     # any field of wavefront_rl.env.params.EnvParams
    snr = 100.0
    [ppo]                     # any field of wavefront_rl.agents.ppo.PPOConfig
    total_timesteps = 10_000_000

Overrides are ``key=value`` strings; ``key`` is a field name of either section (the names do not
overlap) or ``env.key`` / ``ppo.key``, and ``value`` is read as TOML (``snr=none`` or
``snr=None`` means noise-free).
"""

from __future__ import annotations

import dataclasses
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from ..agents.ppo import PPOConfig
from ..env.params import EnvParams

ENV_FIELDS = EnvParams.field_names()
PPO_FIELDS = tuple(f.name for f in dataclasses.fields(PPOConfig))


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the problem in one line."""


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """A fully resolved run: seeds, environment and algorithm parameters."""

    seeds: tuple[int, ...]
    env: EnvParams
    ppo: PPOConfig

    def to_dict(self) -> dict[str, Any]:
        # TOML has no null: an absent optional value is written as the string "none"
        env = {k: ("none" if v is None else v) for k, v in dataclasses.asdict(self.env).items()}
        # optional algorithm keys that are off (None) are left out, so that adding one keeps
        # the fingerprint of earlier runs
        ppo = {k: v for k, v in dataclasses.asdict(self.ppo).items() if v is not None}
        ppo["hidden_sizes"] = list(ppo["hidden_sizes"])
        return {"seeds": list(self.seeds), "env": env, "ppo": ppo}

    def to_toml(self) -> str:
        d = self.to_dict()
        lines = ["# Fully resolved wavefront-rl run configuration (absent optional keys are None).",
                 f"seeds = {_toml_value(d['seeds'])}", "", "[env]"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in d["env"].items()]
        lines += ["", "[ppo]"] + [f"{k} = {_toml_value(v)}" for k, v in d["ppo"].items()]
        return "\n".join(lines) + "\n"


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def named_configs() -> list[str]:
    """Names of the configurations shipped in the package."""
    files = resources.files("wavefront_rl") / "configs"
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def read_config_file(name_or_path: str) -> dict[str, Any]:
    """Raw dictionary of a named configuration or a ``.toml`` path."""
    path = Path(name_or_path)
    if name_or_path.endswith(".toml") or path.exists():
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


def parse_override(item: str) -> tuple[str, str, Any]:
    """``"snr=30"`` -> ``("env", "snr", 30)``; raises :class:`ConfigError` naming the problem."""
    if "=" not in item:
        raise ConfigError(f"override {item!r} must look like key=value")
    key, raw = (s.strip() for s in item.split("=", 1))
    section = None
    if "." in key:
        section, key = key.split(".", 1)
        if section not in ("env", "ppo"):
            raise ConfigError(f"override section {section!r} must be 'env' or 'ppo'")
    if section is None:
        section = "env" if key in ENV_FIELDS else "ppo" if key in PPO_FIELDS else None
    allowed = ENV_FIELDS if section == "env" else PPO_FIELDS
    if section is None or key not in allowed:
        import difflib

        close = difflib.get_close_matches(key, ENV_FIELDS + PPO_FIELDS, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ConfigError(f"unknown parameter {key!r}{hint}")
    if raw.lower() == "none":
        return section, key, None
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw  # a bare word: a string such as normalization=per_image
    return section, key, value


def resolve(raw: dict[str, Any], overrides: list[str] = (), seeds=None,
            total_steps: int | None = None) -> RunConfig:
    """Build and validate a :class:`RunConfig` from a raw dictionary and command-line changes."""
    unknown = sorted(set(raw) - {"seeds", "env", "ppo"})
    if unknown:
        raise ConfigError(f"unknown config key(s) {unknown}; allowed: seeds, [env], [ppo]")
    env = dict(raw.get("env", {}))
    ppo = dict(raw.get("ppo", {}))
    for section, fields in (("env", env), ("ppo", ppo)):
        allowed = ENV_FIELDS if section == "env" else PPO_FIELDS
        bad = sorted(set(fields) - set(allowed))
        if bad:
            raise ConfigError(f"unknown [{section}] parameter(s) {bad}")
    for item in overrides:
        section, key, value = parse_override(item)
        (env if section == "env" else ppo)[key] = value
    # TOML has no null: "none" (any case) in either section means an absent optional value
    env, ppo = ({k: (None if isinstance(v, str) and v.lower() == "none" else v) for k, v in d.items()}
                for d in (env, ppo))
    if total_steps is not None:
        ppo["total_timesteps"] = total_steps
    if "hidden_sizes" in ppo:
        ppo["hidden_sizes"] = tuple(ppo["hidden_sizes"])
    for k in ("rms_nm", "wavelength_nm", "snr", "read_noise_e", "pixels_per_lambda_over_d",
              "diversity_pv_waves", "psd_exponent", "tiptilt_cap_lambda_over_d", "action_scale_nm"):
        if isinstance(env.get(k), int) and not isinstance(env.get(k), bool):
            env[k] = float(env[k])
    for k in ("learning_rate", "gamma", "gae_lambda", "clip_range", "vf_coef", "ent_coef",
              "max_grad_norm", "adam_eps", "log_std_init", "target_kl"):
        if isinstance(ppo.get(k), int) and not isinstance(ppo.get(k), bool):
            ppo[k] = float(ppo[k])
    seeds = list(raw.get("seeds", [0]) if seeds is None else seeds)
    if not seeds or not all(isinstance(s, int) and s >= 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise ConfigError(f"seeds must be distinct non-negative integers, got {seeds}")
    try:
        return RunConfig(tuple(seeds), EnvParams(**env), PPOConfig(**ppo))
    except (ValueError, TypeError) as e:
        raise ConfigError(str(e)) from None

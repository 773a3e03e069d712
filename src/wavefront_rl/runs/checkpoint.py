"""Checkpoints and policy files of a run directory: written atomically, checked on load.

* ``checkpoint.msgpack``: the whole batched train state (parameters, optimiser state,
  environments, RNG key, update counter; an off-policy agent's replay buffer), written every
  ``checkpoint_every`` updates, every :data:`CHECKPOINT_SECONDS`, at the end and when the run
  is interrupted; ``checkpoint.json`` beside it records its format, update and the fingerprint
  of the ``config.toml`` it belongs to. Resumable state: never committed to git. A training
  frame by frame through a bench (``wavefront-rl train --bench``) writes the same two files in
  the agent's ``gymnasium_checkpoint_format`` (:func:`save_gymnasium_checkpoint`: parameters,
  optimiser states, PRNG key and counters, no replay buffer: the run's frame log holds it).
* ``policy.msgpack``: what acting needs of every seed (the agent's
  :func:`~wavefront_rl.agents.Agent.acting_params`, float32, with the update and the config
  fingerprint): enough to load, evaluate and compare the agents once the checkpoint is deleted
  (committed results keep only this file).

The formats are the agents' (:class:`wavefront_rl.agents.Agent`), so each file says which agent
wrote it.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import flax.serialization
import jax
import numpy as np

from .._version import __version__
from .config import ConfigError, RunConfig
from .rundir import atomic_write, file_fingerprint, fingerprint


#: A checkpoint is also written when this many seconds passed since the last one, so that a
#: SIGKILL loses at most about a minute of training whatever ``checkpoint_every`` is.
CHECKPOINT_SECONDS = 60.0


def save_checkpoint(run_dir: Path, state, cfg: RunConfig,
                    checkpoint_every: int | None = None) -> None:
    """Write the train state atomically, then its description (``checkpoint.json``)."""
    extra = {} if checkpoint_every is None else {"checkpoint_every": checkpoint_every}
    _write_checkpoint(run_dir, flax.serialization.to_bytes(state), cfg,
                      cfg.agent.checkpoint_format, int(np.asarray(state.update).max()),
                      extra)


def _write_checkpoint(run_dir: Path, data: bytes, cfg: RunConfig, fmt: str, update: int,
                      extra: dict) -> None:
    """``checkpoint.msgpack`` (``data``), then ``checkpoint.json``: its format, update counter,
    config fingerprint, version, SHA-256 and ``extra``; both atomically, in that order."""
    atomic_write(run_dir / "checkpoint.msgpack", data)
    meta = {"format": fmt, "update": int(update),
            "fingerprint": file_fingerprint(run_dir) or fingerprint(cfg), "version": __version__,
            "action_scale_nm": cfg.env.resolved_action_scale_nm,
            "strehl_definition": cfg.env.strehl_definition, "sha256": sha256_of(data), **extra}
    atomic_write(run_dir / "checkpoint.json", json.dumps(meta, indent=1).encode())


def save_gymnasium_checkpoint(run_dir: Path, blob: dict, cfg: RunConfig, **extra) -> None:
    """Write the checkpoint of a training frame by frame through the Gymnasium interface
    (``wavefront-rl train --bench``, :mod:`wavefront_rl.bench.train`), in the agent's
    ``gymnasium_checkpoint_format``.

    Parameters
    ----------
    blob : dict
        What to store: ``"params"`` (leading axis members, one), ``"update"`` (``(1,)``: the
        learning iterations done) and anything else the trainer restores (optimiser states,
        PRNG key, counters): a pytree :func:`flax.serialization.to_bytes` writes.
    **extra
        Entries of ``checkpoint.json`` beside the usual ones (JSON values).
    """
    fmt = cfg.agent.gymnasium_checkpoint_format
    if fmt is None:
        raise ConfigError(f"agent {cfg.agent.name!r} does not train through the Gymnasium interface")
    _write_checkpoint(run_dir, flax.serialization.to_bytes(blob), cfg, fmt,
                      int(np.asarray(blob["update"]).max()), extra)


def load_gymnasium_checkpoint(run_dir: Path, cfg: RunConfig) -> tuple[dict, dict]:
    """``(meta, raw)`` of a checkpoint written by :func:`save_gymnasium_checkpoint`: its
    ``checkpoint.json`` and the restored state dict of its ``checkpoint.msgpack``, whose
    SHA-256 is checked first; :class:`ConfigError` (one line) if either is missing, corrupt,
    damaged or of another run."""
    fmt = cfg.agent.gymnasium_checkpoint_format
    meta = read_checkpoint_meta(run_dir, cfg, formats=(fmt,))
    ckpt = run_dir / "checkpoint.msgpack"
    data = _read_checked(ckpt, meta.get("sha256"), "checkpoint.json")
    try:
        raw = flax.serialization.msgpack_restore(data)
        update = int(np.asarray(raw["update"]).max())
    except Exception as e:  # msgpack / structure errors: a corrupt or foreign file
        raise ConfigError(f"{ckpt} is corrupt or does not match the run ({type(e).__name__})") from None
    if update != meta["update"]:
        raise ConfigError(f"{ckpt} does not match checkpoint.json (update counter differs)")
    return meta, raw


def read_checkpoint_meta(run_dir: Path, cfg: RunConfig, formats: tuple | None = None) -> dict:
    """``checkpoint.json`` of a run, checked against the run; :class:`ConfigError` if it is
    missing, corrupt, foreign or written by another configuration. ``formats``: the formats
    accepted (default: the agent's train-state checkpoint, what ``--resume`` continues)."""
    agent = cfg.agent
    formats = (agent.checkpoint_format,) if formats is None else formats
    meta_path, ckpt = run_dir / "checkpoint.json", run_dir / "checkpoint.msgpack"
    if not ckpt.is_file() or not meta_path.is_file():
        raise ConfigError(f"{run_dir} has no checkpoint yet (checkpoint.msgpack + checkpoint.json)")
    try:
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise ConfigError(f"{meta_path} is corrupt") from None
    fmt = meta.get("format") if isinstance(meta, dict) else None
    if fmt not in formats:
        if fmt is not None and fmt == agent.gymnasium_checkpoint_format:
            raise ConfigError(f"{ckpt} is the checkpoint of a training through a bench: resume it "
                              f"with wavefront-rl train --resume {run_dir} --bench ADDRESS")
        if fmt is not None and fmt == agent.checkpoint_format:
            raise ConfigError(f"{ckpt} is the checkpoint of a training in simulation, not through "
                              f"a bench: resume it without --bench")
        raise ConfigError(f"{ckpt} is not a wavefront-rl {cfg.agent.name.upper()} checkpoint "
                          f"(format {fmt!r})")
    # A checkpoint belongs to the config.toml beside it: the fingerprint is that of the file as
    # the run wrote it, which also holds for runs written by an older version of to_toml.
    if meta.get("fingerprint") not in {fingerprint(cfg), file_fingerprint(run_dir)}:
        raise ConfigError(f"{ckpt} was written by a different configuration than {run_dir}/config.toml")
    if not isinstance(meta.get("update"), int):
        raise ConfigError(f"{meta_path} is corrupt (no update counter)")
    return meta


def load_checkpoint(run_dir: Path, cfg: RunConfig, template):
    """Restore the whole train state, checking that it belongs to this run (to resume it).

    ``template``: a fresh train state of the run (its structure; the trainer's ``init``)."""
    meta = read_checkpoint_meta(run_dir, cfg)
    ckpt = run_dir / "checkpoint.msgpack"
    data = _read_checked(ckpt, meta.get("sha256"), "checkpoint.json")
    try:
        raw = flax.serialization.msgpack_restore(data)
        data = None  # the file's bytes: an off-policy checkpoint is mostly its replay buffer (GBs)
        # Checkpoints written before the numeric parameters were traced have no "numbers", and
        # older ones lack those traced since (lr_schedule, total_timesteps): they are those of
        # the configuration.
        expected = flax.serialization.to_state_dict(template.numbers)
        numbers = raw.setdefault("numbers", {})
        for group, values in expected.items():
            for name, value in values.items():
                numbers.setdefault(group, {}).setdefault(name, value)
        state = flax.serialization.from_state_dict(template, raw)
    except Exception as e:  # msgpack / structure errors: a corrupt or foreign file
        raise ConfigError(f"{ckpt} is corrupt or does not match the run ({type(e).__name__})") from None
    if int(np.asarray(state.update).max()) != meta["update"]:
        raise ConfigError(f"{ckpt} does not match checkpoint.json (update counter differs)")
    return state


def sha256_of(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _read_checked(path: Path, expected: str | None, where: str) -> bytes:
    """The bytes of ``path``, checked against the SHA-256 recorded in ``where`` (files written
    before checksums were recorded have none, and are read unchecked)."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ConfigError(f"cannot read {path}: {e.strerror or e}") from None
    if expected is not None and sha256_of(data) != expected:
        raise ConfigError(f"{path} is corrupt: its SHA-256 differs from the one in {where} "
                          "(the file was damaged after it was written)")
    return data


#: The checksum file of ``policy.msgpack``, in ``sha256sum`` format (``sha256sum -c`` reads it).
POLICY_CHECKSUM = "policy.sha256"


def write_policy_checksum(run_dir: Path, data: bytes | None = None) -> None:
    """Write ``policy.sha256`` for the ``policy.msgpack`` of ``run_dir`` (or for ``data``)."""
    data = (run_dir / "policy.msgpack").read_bytes() if data is None else data
    atomic_write(run_dir / POLICY_CHECKSUM, f"{sha256_of(data)}  policy.msgpack\n".encode())


def _policy_checksum(run_dir: Path) -> str:
    """The SHA-256 that ``policy.sha256`` records; a missing file is an error, not a reason to
    read the policy unchecked (every run since checksums were recorded writes it)."""
    path = run_dir / POLICY_CHECKSUM
    if not path.is_file():
        raise ConfigError(f"{path} is missing: policy.msgpack cannot be checked for damage; if "
                          f"you trust it, record its checksum with: cd {run_dir} && "
                          f"sha256sum policy.msgpack > {POLICY_CHECKSUM}")
    text = path.read_text(errors="replace").split()
    if not text or len(text[0]) != 64:
        raise ConfigError(f"{path} is damaged (no SHA-256 in it)")
    return text[0]


def save_policy(run_dir: Path, state, cfg: RunConfig) -> None:
    """Write ``policy.msgpack``: what acting needs of every seed (the agent's
    ``acting_params``, float32) with the update and config fingerprint, a fraction of the
    checkpoint's size (what a committed result keeps; :func:`load_policy_params` reads it when
    there is no checkpoint), then its checksum ``policy.sha256``."""
    agent = cfg.agent
    params = jax.tree.map(lambda x: np.asarray(x, np.float32) if np.issubdtype(np.asarray(x).dtype, np.floating)
                          else np.asarray(x), agent.acting_params(state.params))
    blob = {"format": agent.policy_format, "update": int(np.asarray(state.update).max()),
            "fingerprint": file_fingerprint(run_dir) or fingerprint(cfg), "params": params}
    data = flax.serialization.msgpack_serialize(blob)
    atomic_write(run_dir / "policy.msgpack", data)
    write_policy_checksum(run_dir, data)


def load_policy_params(run_dir: Path, cfg: RunConfig, everything: bool = False):
    """The policy parameters of every seed (leading axis seeds), read without building a train
    state: ``policy.msgpack`` when there is no checkpoint or when it is the checkpoint's update
    (it is the smaller file: an off-policy checkpoint holds the replay buffer), else the
    checkpoint's ``params`` entry; checksums verified, shapes checked against the run. The
    checkpoint of a training through a bench (``train --bench``) counts as a checkpoint.

    This is what loading a trained policy needs; it costs a file read, no environment resets
    and no compilation. ``everything``: read the checkpoint's parameters whenever there is a
    checkpoint (all of them, the critic too, where the policy file may keep only what acting
    needs), to start another training from them.
    """
    agent = cfg.agent
    ckpt, policy = run_dir / "checkpoint.msgpack", run_dir / "policy.msgpack"
    formats = tuple(f for f in (agent.checkpoint_format, agent.gymnasium_checkpoint_format) if f)
    ckpt_meta = read_checkpoint_meta(run_dir, cfg, formats) if ckpt.is_file() else None
    raw = None
    if policy.is_file():
        data = _read_checked(policy, _policy_checksum(run_dir), POLICY_CHECKSUM)
        try:
            raw = flax.serialization.msgpack_restore(data)
        except Exception:
            raw = None
    if ckpt_meta is None and not (isinstance(raw, dict) and raw.get("format") == agent.policy_format):
        if not policy.is_file():
            raise ConfigError(f"{run_dir} has no checkpoint yet and no policy.msgpack")
        raise ConfigError(f"{policy} is corrupt or not a wavefront-rl policy file")
    use_policy = isinstance(raw, dict) and raw.get("format") == agent.policy_format and (
        ckpt_meta is None or (raw.get("update") == ckpt_meta["update"] and not everything))
    if use_policy:
        if raw.get("fingerprint") not in {fingerprint(cfg), file_fingerprint(run_dir)}:
            raise ConfigError(f"{policy} was written by a different configuration than "
                              f"{run_dir}/config.toml")
        meta, path = {"update": raw["update"]}, policy
    else:
        meta, path = ckpt_meta, ckpt
        data = _read_checked(ckpt, meta.get("sha256"), "checkpoint.json")
        try:
            raw = flax.serialization.msgpack_restore(data)
        except Exception as e:
            raise ConfigError(f"{ckpt} is corrupt or does not match the run ({type(e).__name__})") from None
    try:
        params, update = raw["params"], np.asarray(raw["update"])
        params = agent.restore_params(params, cfg.env, cfg.algo, len(cfg.seeds))
    except Exception as e:  # msgpack / structure errors: a corrupt or foreign file
        raise ConfigError(f"{path} is corrupt or does not match the run ({type(e).__name__}: {e})") from None
    if int(update.max()) != meta["update"]:
        raise ConfigError(f"{path} does not match checkpoint.json (update counter differs)")
    return jax.tree.map(np.asarray, params)

"""Agents trained by ``hjgym train``: loading them as controllers, and the ones shipped with hjgym.

A trained agent is a folder holding ``model.zip`` (stable-baselines3's archive), ``config.json``
(the training config, the observation scaling, the command, time and machine) and
``episodes.csv`` (the per-episode record of training). The agent sees observations scaled from
the observation box onto [-1, 1] (`scale_observation`); `load_agent` applies the same map, so the
controller takes the environment's observations as they are.

Loading never unpickles. stable-baselines3's own ``PPO.load`` unpickles every serialized entry of
the archive's ``data``, so an archive from someone else can run any code on load. `load_agent`
reads instead only plain values: the policy's structure from the readable fields of ``data``
(the algorithm, ``policy_kwargs``, the spaces' shapes and bounds), and its weights from
``policy.pth`` with ``torch.load(weights_only=True)``. It refuses an archive whose ``data`` holds a
serialized object other than those stable-baselines3 writes itself (`SB3_SERIALIZED_ENTRIES`,
none of which it reads), naming the entry. stable-baselines3 and torch load here, on use.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np

from hjgym.controllers import SB3Controller

__all__ = ["AGENTS_DIR", "ALGORITHMS", "SB3_SERIALIZED_ENTRIES", "ObservationScaler", "UnsafeAgentError",
           "agents_index", "find_agent", "load_agent", "load_policy", "scale_observation", "shipped_agents",
           "write_agents_index"]

#: the agents shipped with hjgym (``hjgym/baselines/agents/<name>/``, package data)
AGENTS_DIR = Path(__file__).resolve().parent / "agents"

ALGORITHMS = ("ppo", "sac")
#: the jax backend's algorithms (`hjgym.baselines.jax_training`) and the module of each
JAX_LEARNERS = {"ppo": "hjgym.baselines.jax_ppo", "sac": "hjgym.baselines.jax_sac"}
#: an agent folder's network: stable-baselines3's archive, or the JAX backend's (`JAX_LEARNERS`)
AGENT_FILES = ("model.zip", "policy.npz")


def scale_observation(obs, low, high) -> np.ndarray:
    """The affine map of the box [low, high] onto [-1, 1] (components with low == high map to 0)."""
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    span = np.where(high > low, high - low, 1.0)
    return (2.0 * (np.asarray(obs, np.float64) - low) / span - 1.0).astype(np.float32)


class ObservationScaler:
    """`scale_observation` for fixed bounds, as a picklable callable."""

    def __init__(self, low, high):
        self.low = np.asarray(low, np.float64)
        self.high = np.asarray(high, np.float64)

    def __call__(self, obs):
        return scale_observation(obs, self.low, self.high)


def algorithm_class(name: str):
    """The stable-baselines3 class of ``"ppo"`` or ``"sac"`` (imports stable-baselines3)."""
    if name not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {name!r}; expected one of {ALGORITHMS}")
    from hjgym._extras import require

    require("rl", f"the {name.upper()} agent")
    import stable_baselines3

    return {"ppo": stable_baselines3.PPO, "sac": stable_baselines3.SAC}[name]


#: entries of an archive's ``data`` that stable-baselines3 (2.x) writes as pickled objects, for
#: PPO and SAC: `load_policy` reads none of them (the readable fields beside them are enough)
SB3_SERIALIZED_ENTRIES = frozenset({
    "policy_class", "observation_space", "action_space", "lr_schedule", "clip_range", "clip_range_vf",
    "rollout_buffer_class", "replay_buffer_class", "replay_buffer_kwargs", "train_freq", "action_noise",
    "_last_obs", "_last_episode_starts", "_last_original_obs", "ep_info_buffer", "ep_success_buffer",
})
#: the policy each algorithm builds (its module and class, as the archive's ``policy_class`` names them)
_POLICIES = {"ppo": ("stable_baselines3.common.policies", "ActorCriticPolicy"),
             "sac": ("stable_baselines3.sac.policies", "SACPolicy")}


class UnsafeAgentError(ValueError):
    """An agent archive that cannot be loaded without running code from it (the message names the entry)."""


def find_agent(path) -> Path | None:
    """The agent folder ``path`` names (a folder, its ``model.zip``, or a shipped agent's name), or None."""
    path = Path(path)
    if path.suffix == ".zip":
        path = path.parent
    for folder in (path, AGENTS_DIR / path):
        if (folder / "config.json").is_file() and any((folder / f).is_file() for f in AGENT_FILES):
            return folder
    return None


def _folder(path) -> Path:
    folder = find_agent(path)
    if folder is None:
        raise FileNotFoundError(f"{path} is not an agent folder (it needs config.json and model.zip or policy.npz); "
                                f"shipped agents: {shipped_agents()}")
    return folder


def _serialized(value) -> bool:
    """Whether a ``data`` value holds a pickled object anywhere (SB3 marks them ``":serialized:"``)."""
    if isinstance(value, dict):
        return ":serialized:" in value or any(_serialized(v) for v in value.values())
    if isinstance(value, list):
        return any(_serialized(v) for v in value)
    return False


def _box(entry: dict, what: str, where: str):
    """A gymnasium Box from the readable fields SB3 writes beside a pickled space."""
    from gymnasium.spaces import Box

    try:
        if entry.get(":type:") != "<class 'gymnasium.spaces.box.Box'>":
            raise ValueError(f"a {entry.get(':type:')} (hjgym loads agents with Box spaces)")
        shape = tuple(int(n) for n in (entry["_shape"]))
        dtype = np.dtype(str(entry["dtype"]))
        low, high = (np.array([float(t) for t in str(entry[k]).replace("[", " ").replace("]", " ").split()], dtype)
                     for k in ("low", "high"))
        return Box(low.reshape(shape), high.reshape(shape), shape, dtype)
    except (KeyError, TypeError, ValueError) as exc:
        raise UnsafeAgentError(f"{where}: cannot read the {what} from its plain fields ({exc})") from None


def load_policy(archive, algo: str):
    """The policy (a stable-baselines3 ``BasePolicy``, in evaluation mode) of the archive ``archive``
    (``model.zip``), built from plain values only (see the module docstring). Raises
    `UnsafeAgentError` for an archive that carries other serialized objects or a policy it cannot
    rebuild that way."""
    if algo not in _POLICIES:
        raise ValueError(f"unknown algorithm {algo!r}; expected one of {ALGORITHMS}")
    from hjgym._extras import require

    require("rl", f"the {algo.upper()} agent")
    import importlib

    import torch

    where = str(archive)
    try:
        with zipfile.ZipFile(archive) as z:
            data = json.loads(z.read("data"))
            raw_weights = z.read("policy.pth")
    except (OSError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
        raise ValueError(f"{where} is not a stable-baselines3 archive with data and policy.pth ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{where}: its data is not a JSON object")
    unknown = sorted(k for k, v in data.items() if _serialized(v) and k not in SB3_SERIALIZED_ENTRIES)
    if unknown:
        raise UnsafeAgentError(f"{where}: the entry {unknown[0]!r} of its data is a serialized (pickled) object, "
                               f"which stable-baselines3 does not write there; refusing the archive (hjgym never "
                               f"unpickles, and a trained agent carries only {sorted(SB3_SERIALIZED_ENTRIES)})")
    module, name = _POLICIES[algo]
    described = data.get("policy_class") or {}
    if described.get("__module__") != module or f"{name}.__init__" not in str(described.get("__init__", "")):
        raise UnsafeAgentError(f"{where}: its policy is not stable-baselines3's {name} (a custom policy class "
                               "cannot be rebuilt without unpickling it)")
    kwargs = data.get("policy_kwargs") or {}
    if not isinstance(kwargs, dict):
        raise UnsafeAgentError(f"{where}: its policy_kwargs are not plain values: {kwargs!r}")
    kwargs = dict(kwargs)
    if algo == "ppo":
        kwargs.setdefault("use_sde", bool(data.get("use_sde", False)))
    spaces = [_box(data.get(k) or {}, k.replace("_", " "), where) for k in ("observation_space", "action_space")]
    try:
        weights = torch.load(io.BytesIO(raw_weights), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises UnpicklingError, RuntimeError, ...
        raise UnsafeAgentError(f"{where}: its policy.pth is not plain tensors ({type(exc).__name__}: "
                               f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    policy_class = getattr(importlib.import_module(module), name)
    policy = policy_class(*spaces, lambda _: 0.0, **kwargs)
    try:
        policy.load_state_dict(weights)
    except (RuntimeError, TypeError, AttributeError) as exc:
        raise ValueError(f"{where}: its weights do not fit the policy its data describes ({exc})") from None
    policy.set_training_mode(False)
    return policy


def load_agent(path, *, deterministic: bool = True, action_space=None) -> SB3Controller:
    """The agent in ``path`` (a folder written by ``hjgym train``, its ``model.zip``, or the name of a
    shipped agent) as a controller taking raw observations. Nothing in the files is unpickled
    (`load_policy`)."""
    folder = _folder(path)
    config = json.loads((folder / "config.json").read_text())
    if (folder / "policy.npz").is_file():  # trained by the jax backend
        import importlib

        algo = config["train"]["algo"]
        if algo not in JAX_LEARNERS:
            raise ValueError(f"{folder}: its config names algorithm {algo!r}; the jax backend has "
                             f"{sorted(JAX_LEARNERS)}")
        module = importlib.import_module(JAX_LEARNERS[algo])
        model, header = module.load_policy(folder / "policy.npz")
        controller = module.controller(model, header["meta"], name=folder.name)
        controller.config = config
        return controller
    policy = load_policy(folder / "model.zip", config["train"]["algo"])
    scaling = config["observation_scaling"]
    controller = SB3Controller(policy, deterministic=deterministic, action_space=action_space,
                               obs_transform=ObservationScaler(scaling["low"], scaling["high"]))
    controller.config = config
    return controller


def agents_index(folder=None) -> list[dict]:
    """One record per agent folder under ``folder`` (default `AGENTS_DIR`): what it is, the command
    that trained it, its training time and machine, and its final evaluation."""
    folder = Path(folder) if folder is not None else AGENTS_DIR
    out = []
    for cfg_path in sorted(folder.glob("*/config.json")):
        c = json.loads(cfg_path.read_text())
        t = c["train"]
        out.append({"name": cfg_path.parent.name, "env_id": t["env_id"], "algo": t["algo"], "filter": t["filter"],
                    "gamma": t["gamma"], "epsilon": t["epsilon"], "env_kwargs": t["env_kwargs"], "steps": t["steps"],
                    "seed": t["seed"], "command": c["command"], "wall_time_s": round(c["wall_time_s"], 1),
                    "date": c["date"], "machine": c["machine"], "training": c["training"],
                    "evaluation": c["evaluation"]})
    return out


def write_agents_index(folder=None) -> Path:
    """Write ``agents.json`` and ``README.md`` (a table) in the agents folder; returns the README."""
    folder = Path(folder) if folder is not None else AGENTS_DIR
    index = agents_index(folder)
    (folder / "agents.json").write_text(json.dumps(index, indent=2) + "\n")
    lines = ["# Shipped agents", "",
             "stable-baselines3 agents trained by `hjgym train`, used as nominal controllers: "
             "`hjgym.baselines.load_agent(NAME)` or `make_controller(\"agent\", env, path=NAME)` (observations "
             "raw; the controller scales them as in training). Each folder: `model.zip`, `config.json` (config, "
             "command, time, machine, versions, evaluation), `episodes.csv` (the training record). "
             "Build the environment with the agent's `env_kwargs` (e.g. the rocket's `action_repeat`).", "",
             "| agent | env | filter in training | steps | train time s | violations in training | "
             "final return (filtered) | final success (filtered) | command |",
             "|---|---|---|---:|---:|---:|---:|---:|---|"]
    for a in index:
        ev = a["evaluation"].get("filtered") or a["evaluation"].get("unfiltered") or {}
        lines.append(f"| {a['name']} | {a['env_id']} | {a['filter']} | {a['steps']:,} | {a['wall_time_s']:.0f} | "
                     f"{a['training']['violations']:g} | {ev.get('mean_return', float('nan')):.1f} | "
                     f"{ev.get('success_rate', float('nan')):.2f} | `{a['command']}` |")
    machines = {f"{a['machine']['cpu']}, {a['machine']['cores']} cores" for a in index}
    lines += ["", f"Machine: {'; '.join(sorted(machines))} (shared; one torch thread).", ""]
    readme = folder / "README.md"
    readme.write_text("\n".join(lines))
    return readme


def shipped_agents() -> list[str]:
    """Names of the agents in `AGENTS_DIR`."""
    if not AGENTS_DIR.is_dir():
        return []
    return sorted(p.name for p in AGENTS_DIR.iterdir() if find_agent(p) is not None)

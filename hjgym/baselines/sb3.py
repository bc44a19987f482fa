"""Agents trained by ``hjgym train``: loading them as controllers, and the ones shipped with hjgym.

A trained agent is a folder holding ``model.zip`` (stable-baselines3), ``config.json`` (the
training config, the observation scaling, the command, time and machine) and ``episodes.csv``
(the per-episode record of training). The agent sees observations scaled from the observation
box onto [-1, 1] (`scale_observation`); `load_agent` applies the same map, so the controller
takes the environment's observations as they are. stable-baselines3 and torch load here, on use.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hjgym.baselines.protocol import SB3Controller

__all__ = ["AGENTS_DIR", "ALGORITHMS", "ObservationScaler", "agents_index", "load_agent", "scale_observation",
           "shipped_agents", "write_agents_index"]

#: the agents shipped with the repository (``leaderboards/agents/<name>/``)
AGENTS_DIR = Path(__file__).resolve().parents[2] / "leaderboards" / "agents"

ALGORITHMS = ("ppo", "sac")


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


def _folder(path) -> Path:
    path = Path(path)
    if path.suffix == ".zip":
        path = path.parent
    if not path.is_dir() and (AGENTS_DIR / path).is_dir():
        path = AGENTS_DIR / path
    if not (path / "config.json").is_file() or not (path / "model.zip").is_file():
        raise FileNotFoundError(f"{path} is not an agent folder (it needs model.zip and config.json); shipped "
                                f"agents: {shipped_agents()}")
    return path


def load_agent(path, *, deterministic: bool = True, action_space=None) -> SB3Controller:
    """The agent in ``path`` (a folder written by ``hjgym train``, its ``model.zip``, or the name of a
    shipped agent) as a controller taking raw observations."""
    folder = _folder(path)
    config = json.loads((folder / "config.json").read_text())
    model = algorithm_class(config["train"]["algo"]).load(folder / "model.zip", device="cpu")
    scaling = config["observation_scaling"]
    controller = SB3Controller(model, deterministic=deterministic, action_space=action_space,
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
    return sorted(p.name for p in AGENTS_DIR.iterdir() if (p / "config.json").is_file() and (p / "model.zip").is_file())

"""The training-under-a-filter experiment: agents trained with no filter, with LR and with smooth blending.

A ``"train-then-evaluate"`` manifest (`hjgym.boards.manifest`: the boards' shared header, then the
kind's keys; JSON, the only place a configuration is untyped) names, per environment, the
algorithm, the steps, the environment's arguments and the arms (filter and parameters), and the
seeds. `run` trains every (environment, arm, seed) with `hjgym.baselines.train` into
``<out>/runs/<env>-<arm>-s<seed>/`` (a finished run is kept, so an interrupted sweep resumes),
deletes the models but those of the ``ship_seed``, which go to ``hjgym/baselines/agents/`` (shipped
in the package) as nominal controllers; `summarize` writes ``results.json``, ``README.md`` (the
table) and ``training.png`` (cumulative violations and episode return against training steps, mean
and range over seeds).

    hjgym train-board training_under_filter [--only dubins]     # or hjgym leaderboard training_under_filter
    hjgym train-board training_under_filter --summarize
"""

from __future__ import annotations

import csv
import json
import shutil
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hjgym._files import atomic_write_bytes
from hjgym.boards.index import write_index
from hjgym.boards.manifest import read_manifest

__all__ = ["Manifest", "load_manifest", "run", "run_training_board", "summarize"]


@dataclass
class Manifest:
    board: str
    seeds: list[int]
    envs: dict[str, dict]
    kind: str = "train-then-evaluate"
    title: str = ""
    description: str = ""
    n_envs: int = 4
    eval_episodes: int = 10
    ship_seed: int | None = 0
    agents_dir: str = "hjgym/baselines/agents"
    notes: list[str] = field(default_factory=list)
    path: Path | None = None

    @property
    def out(self) -> Path:
        return self.path.parent if self.path is not None else Path(self.board)


def load_manifest(path) -> Manifest:
    """A ``"train-then-evaluate"`` manifest (`hjgym.boards.manifest`: the boards' shared header,
    then ``seeds``, ``envs`` and the training settings)."""
    path = Path(path)
    data = read_manifest(path, kind="train-then-evaluate")
    unknown = set(data) - (set(Manifest.__dataclass_fields__) - {"path"})
    if unknown:
        raise ValueError(f"{path}: unknown manifest keys {sorted(unknown)}")
    data.setdefault("board", path.parent.name)
    missing = {"seeds", "envs"} - set(data)
    if missing:
        raise ValueError(f"{path}: a train-then-evaluate board needs {sorted(missing)}")
    if isinstance(data.get("notes"), str):
        data["notes"] = [data["notes"]] if data["notes"] else []
    manifest = Manifest(**data, path=path)
    for env, spec in manifest.envs.items():
        missing = {"algo", "steps", "arms"} - set(spec)
        if missing:
            raise ValueError(f"{path}: environment {env!r} needs {sorted(missing)}")
    return manifest


def _config(manifest: Manifest, env: str, arm: str, seed: int):
    from hjgym.baselines.training import TrainConfig

    spec = manifest.envs[env]
    a = spec["arms"][arm]
    return TrainConfig(env_id=env, algo=spec["algo"], filter=a.get("filter", "none"), gamma=a.get("gamma"),
                       epsilon=a.get("epsilon"), steps=spec["steps"], seed=seed, n_envs=manifest.n_envs,
                       env_kwargs=spec.get("env_kwargs", {}), value_grid=spec.get("value_grid"),
                       algo_kwargs=spec.get("algo_kwargs", {}), eval_episodes=manifest.eval_episodes)


def _run_dir(manifest: Manifest, env: str, arm: str, seed: int) -> Path:
    return manifest.out / "runs" / f"{env}-{arm}-s{seed}"


def run(manifest: Manifest, only: list[str] | None = None, seeds: list[int] | None = None,
        progress: bool = True, root: Path = Path(".")) -> None:
    """Train what is missing (see the module docstring)."""
    from hjgym.baselines.training import train, train_command, training_value_function

    for env in manifest.envs:
        if only and env not in only:
            continue
        vfs = {}
        for arm in manifest.envs[env]["arms"]:
            for seed in seeds if seeds is not None else manifest.seeds:
                folder = _run_dir(manifest, env, arm, seed)
                if (folder / "config.json").is_file():
                    continue
                config = _config(manifest, env, arm, seed)
                key = (config.filter in ("none", "cbf"), config.value_grid)
                if key not in vfs:
                    vfs[key] = training_value_function(config, progress=progress)
                command = train_command(config, str(folder))
                print(f"== {env} / {arm} / seed {seed}: {command}", flush=True)
                result = train(config, folder, progress=progress, command=command, value_function=vfs[key])
                t, ev = result.summary["training"], result.summary["evaluation"]
                print(f"   {result.summary['wall_time_s']:.0f} s, {t['violations']:g} violations, "
                      f"{t['interventions']} interventions; final: "
                      + "; ".join(f"{k} return {v['mean_return']:.1f}, violation rate {v['violation_rate']:.2f}"
                                  for k, v in ev.items()), flush=True)
                if manifest.ship_seed is not None and seed == manifest.ship_seed:
                    target = root / manifest.agents_dir / f"{env}-{config.algo}-{arm}"
                    target.mkdir(parents=True, exist_ok=True)
                    for name in ("model.zip", "config.json", "episodes.csv"):
                        shutil.copy2(folder / name, target / name)
                (folder / "model.zip").unlink()  # the shipped copy is enough; the run keeps its record


def _read_rows(folder: Path) -> list[dict]:
    with open(folder / "episodes.csv") as fh:
        return list(csv.DictReader(fh))


def _curve(rows, column: str, grid: np.ndarray) -> np.ndarray:
    """The cumulative ``column`` at each training step of ``grid`` (a step function of the episodes' ends)."""
    t = np.array([int(r["timesteps"]) for r in rows])
    v = np.array([float(r[column]) for r in rows])
    idx = np.searchsorted(t, grid, side="right") - 1
    return np.where(idx >= 0, v[np.maximum(idx, 0)], 0.0)


def _return_curve(rows, grid: np.ndarray, window: int = 20) -> np.ndarray:
    t = np.array([int(r["timesteps"]) for r in rows])
    r = np.array([float(x["return"]) for x in rows])
    smooth = np.array([r[max(0, i - window + 1): i + 1].mean() for i in range(len(r))])
    idx = np.searchsorted(t, grid, side="right") - 1
    return np.where(idx >= 0, smooth[np.maximum(idx, 0)], np.nan)


def _mean_std(values) -> dict:
    a = np.asarray(values, np.float64)
    return {"mean": float(a.mean()), "std": float(a.std()), "values": a.tolist()}


def summarize(manifest: Manifest) -> dict:
    """Aggregate the runs into results.json, README.md and training.png (next to the manifest)."""
    results: dict = {"name": manifest.board, "seeds": manifest.seeds, "envs": {}}
    curves: dict = {}
    for env, spec in manifest.envs.items():
        results["envs"][env] = {}
        grid = np.linspace(0, spec["steps"], 101)
        for arm in spec["arms"]:
            runs = [(seed, _run_dir(manifest, env, arm, seed)) for seed in manifest.seeds]
            runs = [(s, f) for s, f in runs if (f / "config.json").is_file()]
            if not runs:
                continue
            cfgs = [json.loads((f / "config.json").read_text()) for _, f in runs]
            rows = [_read_rows(f) for _, f in runs]
            entry = {
                "seeds": [s for s, _ in runs],
                "filter": spec["arms"][arm],
                "training_violations": _mean_std([c["training"]["violations"] for c in cfgs]),
                "training_interventions": _mean_std([c["training"]["interventions"] for c in cfgs]),
                "training_episodes": _mean_std([c["training"]["episodes"] for c in cfgs]),
                "wall_time_s": _mean_std([c["wall_time_s"] for c in cfgs]),
                "commands": [c["command"] for c in cfgs],
            }
            for which in ("filtered", "unfiltered"):
                evals = [c["evaluation"].get(which) for c in cfgs]
                if all(evals):
                    entry[f"final_{which}"] = {k: _mean_std([e[k] for e in evals])
                                               for k in ("mean_return", "violation_rate", "success_rate",
                                                         "mean_interventions")}
            results["envs"][env][arm] = entry
            curves[(env, arm)] = (grid, np.array([_curve(r, "cum_violations", grid) for r in rows]),
                                  np.array([_return_curve(r, grid) for r in rows]))
        results["envs"][env]["_spec"] = {k: v for k, v in spec.items() if k != "arms"}
    results["machine"] = next(iter(_all_configs(manifest)), {}).get("machine")
    results["versions"] = next(iter(_all_configs(manifest)), {}).get("versions")
    out = manifest.out
    atomic_write_bytes(out / "results.json", (json.dumps(results, indent=2) + "\n").encode())
    _figure(manifest, curves, out / "training.png")
    atomic_write_bytes(out / "README.md", _table(manifest, results).encode())
    write_index(out.parent)
    return results


def _all_configs(manifest: Manifest):
    for folder in sorted((manifest.out / "runs").glob("*/config.json")):
        yield json.loads(folder.read_text())


def _figure(manifest: Manifest, curves: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hjgym.boards.figures import save_figure

    envs = list(manifest.envs)
    fig, axes = plt.subplots(len(envs), 2, figsize=(10, 3.4 * len(envs)), squeeze=False)
    colors = {"none": "#c0392b", "lr": "#2874a6", "sb": "#229954"}
    for row, env in enumerate(envs):
        for arm in manifest.envs[env]["arms"]:
            if (env, arm) not in curves:
                continue
            grid, viol, ret = curves[(env, arm)]
            color = colors.get(arm)
            label = manifest.envs[env]["arms"][arm].get("label", arm)
            for ax, data in ((axes[row, 0], viol), (axes[row, 1], ret)):
                with warnings.catch_warnings():  # steps before the first episode ended: NaN, not plotted
                    warnings.simplefilter("ignore", RuntimeWarning)
                    mean, lo, hi = np.nanmean(data, axis=0), np.nanmin(data, axis=0), np.nanmax(data, axis=0)
                ax.plot(grid, mean, color=color, label=label)
                ax.fill_between(grid, lo, hi, color=color, alpha=0.2)
        axes[row, 0].set_title(f"{env}: cumulative violations during training")
        axes[row, 1].set_title(f"{env}: episode return (mean of the last 20)")
        for ax in axes[row]:
            ax.set_xlabel("training steps")
            ax.grid(alpha=0.3)
        if axes[row, 0].get_legend_handles_labels()[0]:
            axes[row, 0].legend()
    fig.suptitle(f"{manifest.board}: mean and range over seeds {manifest.seeds}")
    fig.tight_layout()
    save_figure(fig, path)


def _fmt(d: dict | None, digits: int = 2) -> str:
    if not d:
        return "-"
    return f"{d['mean']:.{digits}f} ± {d['std']:.{digits}f}"


def _table(manifest: Manifest, results: dict) -> str:
    lines = [f"# {manifest.title or manifest.board}", ""] + ([manifest.description, ""] if manifest.description else [])
    lines += ["Agents trained with no filter, under the least-restrictive filter (LR) and under smooth blending "
              "(SB); the agent learns from the action it proposed (the filter is part of its environment). "
              "Violations: steps with `info['cost'] = 1` during training (a collision ends the episode). Final: "
              f"{manifest.eval_episodes} deterministic episodes of the final policy, under the filter it was "
              "trained with and without any filter. Mean ± std over the seeds.", ""]
    lines += [f"- {n}" for n in manifest.notes]
    lines += ["", "![training curves](training.png)", ""]
    lines += ["| env | algo | arm | steps | violations in training | interventions in training | "
              "final return (training filter) | final violation rate (training filter) | "
              "final success (training filter) | final return (no filter) | final violation rate (no filter) | "
              "final success (no filter) | wall time s |",
              "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for env, arms in results["envs"].items():
        spec = manifest.envs[env]
        for arm, e in arms.items():
            if arm.startswith("_"):
                continue
            unf = e.get("final_unfiltered") or {}
            filt = e.get("final_filtered") or unf  # an agent trained without a filter: the same episodes
            lines.append(f"| {env} | {spec['algo']} | {spec['arms'][arm].get('label', arm)} | {spec['steps']:,} | "
                         f"{_fmt(e['training_violations'], 1)} | {_fmt(e['training_interventions'], 0)} | "
                         f"{_fmt(filt.get('mean_return'), 1)} | {_fmt(filt.get('violation_rate'))} | "
                         f"{_fmt(filt.get('success_rate'))} | {_fmt(unf.get('mean_return'), 1)} | "
                         f"{_fmt(unf.get('violation_rate'))} | {_fmt(unf.get('success_rate'))} | "
                         f"{_fmt(e['wall_time_s'], 0)} |")
    m = results.get("machine") or {}
    lines += ["", f"Machine: {m.get('cpu', '?')}, {m.get('cores', '?')} cores (shared), one torch thread per run; "
              f"versions: {results.get('versions')}.", "",
              "Reproduce: `hjgym train-board " + str(manifest.path) + "` (resumes; "
              "`--summarize` rebuilds this page). Each run's `hjgym train` command is in `results.json` "
              "and in `runs/*/config.json`.", ""]
    return "\n".join(lines)


def run_training_board(manifest_path, *, only=None, seeds=None, summarize_only: bool = False,
                       progress: bool = True) -> Path:
    """``hjgym train-board``: train what the manifest names and is not finished (resuming; ``only``
    some environments, ``seeds`` some seeds), unless ``summarize_only``; then summarise every
    finished run and index the shipped agents. Returns the board's README. Needs the ``rl`` extra
    (to train; also to index the agents) and ``plot`` (its figure): both are checked first."""
    from hjgym._extras import require

    require("rl", "hjgym train-board")
    require("plot", "hjgym train-board (its figure, training.png)")
    manifest = load_manifest(manifest_path)
    if not summarize_only:
        run(manifest, only=only, seeds=seeds, progress=progress)
    summarize(manifest)
    agents = Path(manifest.agents_dir)
    if agents.is_dir():
        from hjgym.baselines.sb3 import write_agents_index

        write_agents_index(agents)
    return manifest.out / "README.md"

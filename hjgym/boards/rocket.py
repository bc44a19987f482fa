"""The rocket's verification report: scenario verification of a trained rocket value function
at several violation rates, the error analysis of its learned set, the paper's (y, z) slice, and
the verification board's page and record (``leaderboards/rocket_verification/README.md`` and
``verification.json``); optionally the weights shipped with the package.

    hjgym leaderboard rocket_verification                # the board: the shipped network, its manifest
    hjgym verify-rocket VF.npz --samples 100000 \\
        --command "hjgym train-value rocket ..." --machine "2-core Intel Xeon ..." \\
        --previous old_verification.json --ship          # a new network: report, and ship it
    hjgym verify-rocket VF.npz --record /tmp/verification.json ... --ship  # reuse a run

The board is a manifest of kind ``"verification"`` (`hjgym.boards.manifest`): beside the header,
``value_function`` (``"shipped"`` or a path), the training's ``command`` and ``machine`` (for the
record), and optionally ``samples`` and ``conditional_rounds`` (`run_verification_board`). Like an
evaluate board it reuses what is stored: the record of the same network is read back, not rolled
out again, unless ``--recompute``.

``VF.npz`` is a file saved by ``hjgym train-value rocket`` (`hjgym.reach.neural.io.save`). The
scenarios are N states uniform in the domain at t = 0 (seed 0) rolled out with RK4 at dt = 0.002
s (`sample_scenarios`); every epsilon is certified from the same rollouts (`certify`), and when N
exceeds 50,000 also from its first 50,000 states alone (the seed-0 draw of N = 50,000 is that
prefix), so a report at larger N stays comparable with one at N = 50,000. ``--ship`` writes the
value function, with the epsilon = 1e-3 result as its ``verification`` record (the level that
`shipped_value_function` applies), to ``hjgym/problems/weights/rocket.npz``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

__all__ = ["VERIFICATION_KEYS", "load_manifest", "rocket_report", "run_verification_board", "verify_and_report"]

#: the keys of a verification manifest beyond the header (`hjgym.boards.manifest.HEADER_KEYS`)
VERIFICATION_KEYS = ("problem", "value_function", "command", "machine", "samples", "conditional_rounds")

EPSILONS = (1e-3, 1e-2, 5e-2)
BETA = 1e-10
DT = 0.002
COMPARE_N = 50_000
#: the conditional certificate's rounds in a report: each is 36,825 rollouts (about 3 min on 2 CPU
#: cores); a set not certified within them is reported as such
CONDITIONAL_ROUNDS = 3
SLICE_Y = np.arange(-150.0, 150.0 + 1e-9, 5.0)
SLICE_Z = np.arange(10.0, 150.0 + 1e-9, 5.0)


def _subset(scenarios, n: int):
    return dataclasses.replace(scenarios, states=scenarios.states[:n], values=scenarios.values[:n],
                               costs=scenarios.costs[:n])


def _error_analysis(scenarios) -> dict:
    """Where the learned reach set {V <= 0} is wrong (liveness): the violating samples' median
    speed, |y| and z against the correctly claimed ones', and how negative their values go."""
    x, v, fails = scenarios.states, scenarios.values, scenarios.costs > 0.0
    claimed = v <= 0.0
    wrong, right = claimed & fails, claimed & ~fails

    def med(mask):
        if not np.any(mask):
            return None
        return {"speed": float(np.median(np.hypot(x[mask, 3], x[mask, 4]))),
                "abs_y": float(np.median(np.abs(x[mask, 0]))), "z": float(np.median(x[mask, 1]))}

    return {"violations_in_learned_set": int(wrong.sum()), "learned": int(claimed.sum()),
            "share_of_learned_set_failing": float(wrong.sum() / max(int(claimed.sum()), 1)),
            "violating_median": med(wrong), "correct_median": med(right),
            "outside_learned_set_landing": float(np.mean(~fails[~claimed])) if np.any(~claimed) else None,
            "lowest_violating_value": float(v[wrong].min()) if np.any(wrong) else None}


def _slice(vf, dynamics) -> dict:
    """V(., 0) and the rollout cost on the paper's slice theta = 0, velocities 0."""
    from hjgym.reach.neural.verification import rollout_costs

    yy, zz = np.meshgrid(SLICE_Y, SLICE_Z)  # (z, y)
    x = np.zeros((yy.size, 6), np.float32)
    x[:, 0], x[:, 1] = yy.ravel(), zz.ravel()
    values = np.asarray(vf.with_level(0.0).value(x, 0.0)).reshape(yy.shape)
    costs = rollout_costs(vf.with_level(0.0), dynamics, x, 0.0, DT, batch_size=x.shape[0]).reshape(yy.shape)
    return {"y": SLICE_Y.tolist(), "z": SLICE_Z.tolist(), "V": np.round(values, 3).tolist(),
            "rollout_cost": np.round(costs, 3).tolist()}


def slice_picture(sl: dict) -> str:
    """The slice as text: rows z from the top, columns y; see the legend line."""
    v, c = np.asarray(sl["V"]), np.asarray(sl["rollout_cost"])
    lines = [f" z \\ y {sl['y'][0]:g} ... {sl['y'][-1]:g}     + learned reach set, policy lands   "
             "x learned reach set, policy fails",
             "                        . outside the learned set, policy lands (conservative)   blank: outside, fails"]
    for i in range(len(sl["z"]) - 1, -1, -1):
        row = "".join(("+" if c[i, j] <= 0 else "x") if v[i, j] <= 0 else ("." if c[i, j] <= 0 else " ")
                      for j in range(len(sl["y"])))
        lines.append(f"  {sl['z'][i]:3.0f} | {row}")
    return "\n".join(lines)


def rocket_report(vf, n_samples: int, seed: int = 0, conditional_rounds: int = CONDITIONAL_ROUNDS) -> dict:
    """Verification of a rocket value function (module docstring): a JSON-able dict.
    ``conditional_rounds`` bounds the conditional certificate's rounds (each rolls out 36,825
    states inside the set, minutes on a CPU)."""
    from hjgym.dynamics import Rocket6D
    from hjgym.problems import get_problem
    from hjgym.reach.neural.verification import (
        certify,
        check_samples,
        conditional_certificate,
        impossible_values,
        sample_scenarios,
    )

    for eps in EPSILONS:
        check_samples(n_samples, eps, BETA)
    dynamics = Rocket6D()
    box = get_problem("rocket").verification_box
    scenarios = sample_scenarios(vf, dynamics, n_samples, dt=DT, seed=seed, box=box)
    out = {"verification": [certify(scenarios, eps, BETA).to_dict() for eps in EPSILONS],
           "errors": _error_analysis(scenarios), "scenario_wall_time_s": scenarios.wall_time_s,
           "boxes": {"training": [np.asarray(vf.lo).tolist(), np.asarray(vf.hi).tolist()],
                     "verification": [list(box[0]), list(box[1])]},
           "impossible_values": impossible_values(vf, COMPARE_N, seed=seed),
           "conditional": conditional_certificate(vf, dynamics, epsilon=1e-3, beta=1e-16, dt=DT, seed=seed,
                                                  box=box, max_rounds=conditional_rounds).to_dict(),
           "verification_command": (f"hjgym.reach.neural.verification.sample_scenarios(vf, Rocket6D(), {n_samples}, "
                                    f"dt={DT}, seed={seed}, box=get_problem('rocket').verification_box) "
                                    f"then certify(eps, beta={BETA:g})")}
    if n_samples > COMPARE_N:
        small = _subset(scenarios, COMPARE_N)
        out[f"verification_n{COMPARE_N}"] = [certify(small, eps, BETA).to_dict() for eps in EPSILONS]
    t0 = time.perf_counter()
    out["slice"] = _slice(vf, dynamics)
    out["slice_wall_time_s"] = time.perf_counter() - t0
    return out


def _table(rows) -> str:
    head = ("| epsilon | beta | N | k | delta | violations in {V <= 0} | in {V <= delta} | verified fraction of the "
            "domain | verified volume |\n|---|---|---|---|---|---|---|---|---|\n")
    return head + "\n".join(
        f"| {r['epsilon']:g} | {r['beta']:.0e} | {r['n_samples']:,} | {r['max_violations']} | {r['delta']:.2f} | "
        f"{r['violations_at_zero']:,} | {r['violations_at_delta']} | {100 * r['verified_fraction']:.2f}% | "
        f"{r['verified_volume']:.3g} |" for r in rows)


def _comparison(previous: dict, record: dict) -> str:
    """Previous shipped network against this one, both at N = 50,000 (seed 0)."""
    new = record.get(f"verification_n{COMPARE_N}", record["verification"])
    old = previous["verification"]
    if old[0]["n_samples"] != new[0]["n_samples"]:
        return ""
    pt, nt = previous.get("training", {}), record["training"]
    lines = ["| | previous network | this network |", "|---|---|---|",
             f"| network, steps, wall time | {pt.get('network')}, {pt.get('steps')} steps, "
             f"{pt.get('wall_time_s', 0):.0f} s | {nt['network']}, {nt['steps']} steps, {nt['wall_time_s']:.0f} s |",
             f"| learned reach set {{V <= 0}} | {100 * old[0]['learned_fraction']:.2f}% | "
             f"{100 * new[0]['learned_fraction']:.2f}% |",
             f"| rollouts succeeding | {100 * old[0]['rollout_success_fraction']:.2f}% | "
             f"{100 * new[0]['rollout_success_fraction']:.2f}% |",
             f"| violations inside {{V <= 0}} | {old[0]['violations_at_zero']:,} | {new[0]['violations_at_zero']:,} |"]
    for o, n in zip(old, new, strict=True):
        lines.append(f"| epsilon = {o['epsilon']:g}: delta, verified share | {o['delta']:.2f}, "
                     f"{100 * o['verified_fraction']:.2f}% | {n['delta']:.2f}, {100 * n['verified_fraction']:.2f}% |")
    return "\n".join(lines)


def _box_text(lo, hi) -> str:
    names = ("y", "z", "theta", "y'", "z'", "theta'")
    return ", ".join(f"{n} in [{a:.4g}, {b:.4g}]" for n, a, b in zip(names, lo, hi, strict=True))


def _boxes_and_checks(record: dict) -> list[str]:
    """Which box the network was trained on and which one verified, and the values no value
    function of l can have (records written before these were kept have neither)."""
    out = []
    boxes = record.get("boxes")
    if boxes:
        same = boxes["training"] == boxes["verification"]
        out += ["## Boxes", "",
                f"- Training box (states sampled for the loss, network inputs normalised by it): "
                f"{_box_text(*boxes['training'])}.",
                "- Verification box (the start states, where scenarios are drawn): "
                + ("the same box." if same else f"{_box_text(*boxes['verification'])}."), ""]
    iv = record.get("impossible_values")
    if iv:
        out += ["## Impossible values", "",
                f"Every value function of this l has min l <= V <= l. Of {iv['n_samples']:,} uniform states of the "
                f"training box at t = {iv['t']:g}, {100 * iv['below_min_l']:.1f}% have V < min l = {iv['min_l']:.2f} "
                f"({100 * iv['learned_below_min_l']:.1f}% of the learned set) and {100 * iv['above_l']:.1f}% have "
                "V > l: a convergence check with no rollout (`hjgym.reach.neural.verification.impossible_values`; "
                "training logs it every log block).", ""]
    cc = record.get("conditional")
    if cc:
        v = record["verification"][0]
        got = (f"no set certified within {cc['rounds']} round(s)" if cc["delta"] is None else
               f"delta = {cc['delta']:.3f}, the set holds {100 * cc['set_fraction']:.2f}% of the box")
        out += ["## Two certificates side by side", "",
                "| certificate | statement | result |", "|---|---|---|",
                f"| hjgym's (domain-wide, `certify`) | with confidence 1 - {v['beta']:g}, at most a fraction "
                f"{v['epsilon']:g} of the verification box lies in the set and violates (N = {v['n_samples']:,}, "
                f"k = {v['max_violations']}) | delta = {v['delta']:.3f}, the set holds "
                f"{100 * v['verified_fraction']:.2f}% of the box |",
                f"| the verification code's (conditional, `conditional_certificate`) | with confidence 1 - "
                f"{cc['beta']:g}, a state drawn in the set violates with probability at most {cc['epsilon']:g} "
                f"(N = {cc['n_samples']:,} drawn inside the set, no violation allowed; {cc['rounds']} round(s), "
                f"violations {list(cc['violations_per_round'])}) | {got} |", ""]
    return out


def markdown(record: dict, previous: dict | None = None) -> str:
    t, c = record["training"], record["config"]
    v = record["verification"]
    e = record["errors"]
    first = v[0]
    ver_n = first["n_samples"]
    wm, cm = e["violating_median"], e["correct_median"]
    where = ("" if wm is None or cm is None else
             f" (median speed {wm['speed']:.0f} m/s against {cm['speed']:.0f} for correctly claimed states, "
             f"|y| {wm['abs_y']:.0f} m against {cm['abs_y']:.0f}, z {wm['z']:.0f} m against {cm['z']:.0f}; "
             f"learned values down to {e['lowest_violating_value']:.1f})")
    steps_after = c["steps"] - c["pretrain_steps"] - c["curriculum_steps"]
    comparison = _comparison(previous, record) if previous else ""
    parts = [
        "# Rocket landing: the learned value function and its verification",
        "",
        "The paper's 6D rocket (liveness: reach the pad |y| < 20, 0 < z < 20 within T = 1 s; l(x) =\n"
        "max(|y| - 20, z - 20, -z); box thrust |u_y|, |u_z| <= 250) has no grid solution: hjgym learns\n"
        "V(x, t) with its own DeepReach implementation (`hjgym.reach.neural`) and verifies it by scenario\n"
        "optimisation. The shipped network is `hjgym/problems/weights/rocket.npz`\n"
        "(`hjgym.problems.shipped.shipped_value_function(\"rocket\")`); the raw numbers are in\n"
        "[verification.json](verification.json). This page is written by\n"
        "`hjgym leaderboard rocket_verification` (from [its manifest](manifest.json)) or `hjgym verify-rocket`\n"
        "(`hjgym/boards/rocket.py`).",
        "",
        f"**Status.** Its policy lands from {100 * first['rollout_success_fraction']:.1f}% of uniformly drawn "
        f"states; its learned\nreach set covers {100 * first['learned_fraction']:.1f}% of the verification box, "
        f"and {100 * e['share_of_learned_set_failing']:.1f}% of that set fails in rollouts (the issue's target: "
        f"under 2%);\nthe set verified at epsilon = 1e-3 is {100 * first['verified_fraction']:.2f}% of the box "
        "(target: at least 20%). The network is\nsmaller than the paper's (4 x 512); `bench/rocket_paper_gpu.sh` "
        "is the prepared paper-size run for a GPU.",
        "",
        "## Training",
        "",
        "| | |",
        "|---|---|",
        f"| command | `{record['command']}` (resumable: run again to continue) |",
        f"| network | {t['network']}, SIREN w0 = {c['w0']:g}, {c['form']} boundary form V = l + (T - t) s NN, "
        f"s = {c['value_scale']:.1f} |",
        "| inputs | (2t/T - 1, y, z, sin theta, cos theta, y', z', theta') normalised by the training box |",
        "| loss | mean abs of min(D_t V + H(x, grad V), l - V), box-control Hamiltonian of `Rocket6D` |",
        f"| schedule | {c['steps']} Adam steps (lr {c['learning_rate']:g}"
        + (f", halved every {c['lr_half_life']:,} steps" if c.get("lr_half_life") else "")
        + f"), batch {c['batch_size']:,}: "
        f"{c['pretrain_steps']} at t = T, curriculum to t = 0 over {c['curriculum_steps']}, then {steps_after} at "
        f"the full horizon; {100 * c['boundary_fraction']:.0f}% of each batch at t = T; backward matmuls "
        f"{c.get('backward_precision', 'float32')} |",
        f"| final loss | {t['final_loss']:.3f} (mean abs residual of the last batch, in l's units per second) |",
        f"| wall time | {t['wall_time_s']:.0f} s ({t['wall_time_s'] / 60:.1f} min), "
        f"{t['steps'] / t['wall_time_s']:.1f} steps/s |",
        f"| machine | {record['machine']}; jax {t['jax']}, {t['backend']} backend |",
        f"| fingerprint | `{record['fingerprint'][:16]}` (problem + config); checkpoint "
        f"`hjgym/problems/weights/checkpoints/rocket-{record['fingerprint'][:16]}.ckpt.npz` |",
        "",
    ]
    parts += _boxes_and_checks(record)
    if comparison:
        parts += ["## Against the previously shipped network (N = 50,000, the same states)", "", comparison, ""]
    parts += [
        "## Verification (scenario optimisation)",
        "",
        f"N = {ver_n:,} states uniform in the domain (y in [-150, 150], z in [10, 150], theta in [-pi, pi],\n"
        "y', z' in [-200, 200], theta' in [-10, 10]) at t = 0, each rolled out to T under the policy of\n"
        f"grad V (the Hamiltonian's bang-bang box control) with RK4, dt = {first['dt']:g} s; a sample violates when "
        "it\nlies in {V <= delta} but its rollout never enters the pad. k is the largest violation count\n"
        "with P[Bin(N, epsilon) <= k] <= beta; delta is the largest level whose sublevel set holds at most\n"
        "k violations. With confidence 1 - beta, the fraction of the domain that lies in {V <= delta} and\n"
        "fails is at most epsilon.",
        "",
        _table(v),
        "",
    ]
    if f"verification_n{COMPARE_N}" in record:
        parts += [f"The same rollouts, first {COMPARE_N:,} states only (the seed-0 draw at N = {COMPARE_N:,}):", "",
                  _table(record[f"verification_n{COMPARE_N}"]), ""]
    parts += [
        f"Learned reach set {{V <= 0}}: {100 * first['learned_fraction']:.2f}% of the domain; rollouts of the "
        f"induced policy succeed\nfrom {100 * first['rollout_success_fraction']:.2f}% of the domain (a lower bound "
        "on the true reach set's share). The shipped\nfile records the epsilon = 1e-3 level as its verified level: "
        f"`shipped_value_function(\"rocket\")`\nis V - ({first['delta']:.2f}), so a filter built on it enforces the "
        "verified set;\n`shipped_value_function(\"rocket\", verified=False)` gives the learned V. Scenario rollouts "
        f"took\n{record['scenario_wall_time_s']:.0f} s.",
        "",
        f"The {e['violations_in_learned_set']:,} violating samples inside {{V <= 0}} "
        f"({100 * e['violations_in_learned_set'] / ver_n:.1f}% of N) are the network's error:\n"
        f"{100 * e['share_of_learned_set_failing']:.1f}% of the learned set fails{where}; "
        f"{100 * (e['outside_learned_set_landing'] or 0):.0f}% of the states outside the learned set land "
        "(conservative there). On the paper's slice (theta = 0, velocities 0):",
        "",
        "```",
        slice_picture(record["slice"]),
        "```",
        "",
        "## What a full run needs",
        "",
        "DeepReach's network and schedule: 4 sine layers of 512 (about 793k parameters), batch 65,536, 120k\n"
        "steps at lr 2e-5, the backward pass in bfloat16. `bench/rocket_paper_gpu.sh` runs it on one GPU through\n"
        "the `device` tool, resumably (a checkpoint under `runs/rocket-paper/` per call). On a 2-core CPU one\n"
        "such step would take about 10 s (scaled from 0.6 s at 3 x 256, batch 16,384), weeks in all.\n"
        "Verification at the DeepReach verification paper's scale (N = 3 million, epsilon = 1e-3, beta = 1e-16)\n"
        "takes about an hour on this CPU, minutes on a GPU.",
        "",
    ]
    return "\n".join(parts)


def _same_network(record: dict, meta: dict) -> bool:
    """Whether a verification record reports the network whose file metadata is ``meta``: the same
    fingerprint (problem + config) and the same training record."""
    return record.get("fingerprint") == meta.get("fingerprint") and record.get("training") == meta.get("training")


def verify_and_report(value_function, *, command: str, machine: str, samples: int = COMPARE_N,
                      previous=None, out_dir="leaderboards/rocket_verification", ship: bool = False, record=None,
                      conditional_rounds: int = CONDITIONAL_ROUNDS, echo=print) -> dict:
    """Verify a rocket value function saved by ``hjgym train-value rocket`` (a ``.npz`` path) and write
    the page ``README.md`` and the record ``verification.json`` into ``out_dir`` (``hjgym verify-rocket``).

    ``command`` and ``machine`` are the training's, for the record; ``previous`` an earlier
    verification.json (a path, or its ``previous`` entry as a dict) to compare with; ``record`` a
    verification.json this function wrote for the same file, whose scenario results are reused
    instead of rolled out again (to ship a report already looked at); ``ship`` also writes the
    weights to ``hjgym/problems/weights/rocket.npz``. Returns the record."""
    from hjgym._files import atomic_write_bytes
    from hjgym.problems.neural import rocket
    from hjgym.problems.shipped import WEIGHTS_DIR
    from hjgym.reach.neural import io as nio

    out = Path(out_dir)
    board = out / "manifest.json"
    if board.is_file():  # the page is README.md: never another board's
        from hjgym.boards.manifest import manifest_kind, read_manifest

        kind = manifest_kind(read_manifest(board))
        if kind != "verification":
            raise ValueError(f"{out} holds a {kind!r} board, whose README.md is its own page: write the verification "
                             "report into another folder (default leaderboards/rocket_verification)")
    vf = nio.load(value_function, rocket()).with_level(0.0)
    meta = vf.metadata
    if not meta.get("training", {}).get("finished"):
        raise ValueError(f"{value_function} is from an unfinished run (training {meta.get('training')})")
    report = {"problem": "rocket", "fingerprint": meta["fingerprint"], "training": meta["training"],
              "config": meta["config"], "command": command, "machine": machine}
    if record:
        done = json.loads(Path(record).read_text())
        if not _same_network(done, meta):
            raise ValueError(f"{record} reports another value function than {value_function}")
        report.update({k: v for k, v in done.items() if k not in report and k != "previous"})
    else:
        report.update(rocket_report(vf, samples, conditional_rounds=conditional_rounds))
    earlier = previous if isinstance(previous, dict) else json.loads(Path(previous).read_text()) if previous else None
    if earlier is not None:
        report["previous"] = {k: earlier.get(k) for k in ("fingerprint", "training", "command", "verification")}
    for r in report["verification"]:
        echo(f"epsilon {r['epsilon']:g}: delta {r['delta']:.3f}, verified {100 * r['verified_fraction']:.3f}%, "
             f"learned {100 * r['learned_fraction']:.2f}%, success {100 * r['rollout_success_fraction']:.2f}%, "
             f"violations at 0: {r['violations_at_zero']}")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "verification.json", (json.dumps(report, indent=1) + "\n").encode())
    atomic_write_bytes(out / "README.md", markdown(report, earlier).encode())
    echo(f"wrote {out / 'README.md'} and {out / 'verification.json'}")
    if ship:
        shipped = vf.with_metadata(verification=report["verification"][0],
                                   verification_other=report["verification"][1:])
        nio.save(shipped, WEIGHTS_DIR / "rocket.npz", meta["fingerprint"])
        echo(f"wrote {WEIGHTS_DIR / 'rocket.npz'}")
    return report


def load_manifest(path) -> dict:
    """A manifest of kind ``"verification"``, checked: the header (`hjgym.boards.manifest.read_manifest`),
    no key outside `VERIFICATION_KEYS`, the rocket as its problem, and ``value_function``, ``command``
    and ``machine`` as strings; a `SpecError` names what is wrong."""
    from hjgym.boards.manifest import HEADER_KEYS, read_manifest
    from hjgym.harness.specs import SpecError

    data = read_manifest(path, "verification")
    unknown = sorted(set(data) - set(HEADER_KEYS) - set(VERIFICATION_KEYS))
    if unknown:
        raise SpecError(f"{path}: unknown keys {unknown}; a verification manifest has {list(VERIFICATION_KEYS)}")
    if data.get("problem", "rocket") != "rocket":
        raise SpecError(f"{path}: 'problem' {data['problem']!r}: only the rocket has a verification report")
    missing = [k for k in ("value_function", "command", "machine") if not isinstance(data.get(k), str)]
    if missing:
        raise SpecError(f"{path}: {missing} must be given, as strings")
    return data


def run_verification_board(path, *, recompute: bool = False, echo=print) -> Path:
    """``hjgym leaderboard`` for a manifest of kind ``"verification"`` (see the module): verify its
    value function and write the page and the record beside the manifest. A stored record of the
    same network (fingerprint and training) is reused unless ``recompute``, keeping its comparison
    with the previous network; a record of another network is replaced. Returns the page's path."""
    from hjgym.problems.neural import rocket
    from hjgym.problems.shipped import WEIGHTS_DIR
    from hjgym.reach.neural import io as nio

    path = Path(path)
    data = load_manifest(path)
    given = data["value_function"]
    source = WEIGHTS_DIR / "rocket.npz" if given == "shipped" else Path(given)
    folder = path.parent
    stored, record, previous = folder / "verification.json", None, None
    if stored.is_file() and not recompute:
        done = json.loads(stored.read_text())
        meta = nio.load(source, rocket()).metadata
        if _same_network(done, meta):
            record, previous = stored, done.get("previous")
        else:
            echo(f"{stored} reports another network than {source}: verifying it again")
    settings = {k: data[k] for k in ("samples", "conditional_rounds") if k in data}
    verify_and_report(source, command=data["command"], machine=data["machine"], previous=previous, out_dir=folder,
                      record=record, echo=echo, **settings)
    return folder / "README.md"

"""Quick check of a floored-rocket checkpoint: fails inside the learned set, verified shares,
start states of RocketLanding-v0 inside the verified set. usage: evalckpt.py CKPT [N]"""
import sys
import time

sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
import numpy as np
from rocket_problem import floored
from train_floored_config import config

from hjgym.boards.rocket import DT, _error_analysis
from hjgym.dynamics import Rocket6D
from hjgym.reach.neural.training import load_checkpoint
from hjgym.reach.neural.verification import certify, impossible_values, sample_scenarios

p = floored()
n = int(sys.argv[2]) if len(sys.argv) > 2 else 10000
vf, _, step, hist, wall, checks = load_checkpoint(sys.argv[1], p, config(step_count=10**6))
print("step", step, "loss", hist[-1][1] if len(hist) else None, "wall", round(wall))
t = time.perf_counter()
sc = sample_scenarios(vf, Rocket6D(), n, dt=DT, seed=0, box=p.verification_box)
print("rollouts", round(time.perf_counter() - t), "s")
err = _error_analysis(sc)
print("learned share", err["learned"] / n, "fails in learned", round(err["share_of_learned_set_failing"], 4),
      "outside landing", err["outside_learned_set_landing"])
for eps in (1e-2, 1e-3):
    try:
        r = certify(sc, eps, 1e-10)
        print(f"eps {eps}: delta {r.delta:.3f} verified fraction {r.verified_fraction:.4f}")
        if eps == 1e-3:
            delta = r.delta
    except ValueError as e:
        print(eps, e)
print("impossible", impossible_values(vf, 20000))
# RocketLanding-v0 start states: |y| in [40,100], z in [40,100], rest 0
rng = np.random.default_rng(0)
m = 2000
x = np.zeros((m, 6), np.float32)
x[:, 0] = rng.choice([-1, 1], m) * rng.uniform(40, 100, m)
x[:, 1] = rng.uniform(40, 100, m)
v = np.asarray(vf.with_level(0.0).value(x, 0.0))
for name, lvl in (("learned 0", 0.0), ("verified 1e-3", delta if "delta" in dir() else None)):
    if lvl is not None:
        print(f"starts inside at {name} ({lvl:.3f}): {np.mean(v <= lvl):.3f}")

"""Switch the rocket preset to the floored training box and the new config (run once the run is in)."""
import pathlib

p = pathlib.Path(__file__).resolve().parents[2] / "hjgym/problems/neural.py"
s = p.read_text()
old_doc = '''    """The paper's rocket landing (its section IV): reach the pad |y| < 20, 0 < z < 20 within 1 s.

    l(x) = max(|y| - 20, z - 20, -z); DeepReach's domain y in [-150, 150], z in [10, 150],
    theta in [-pi, pi], y', z' in [-200, 200], theta' in [-10, 10].
    """
    return NeuralProblem(
        "rocket", Rocket6D(), ROCKET_LAYOUT.pad_target(),
        lo=(-150.0, 10.0, -math.pi, -200.0, -200.0, -10.0), hi=(150.0, 150.0, math.pi, 200.0, 200.0, 10.0),
        horizon=1.0, mode="liveness")'''
new_doc = '''    """The paper's rocket landing (its section IV): reach the pad |y| < 20, 0 < z < 20 within 1 s.

    l(x) = max(|y| - 20, z - 20, -z). Verified on DeepReach's domain, the paper's start states:
    y in [-150, 150], z in [10, 150], theta in [-pi, pi], y', z' in [-200, 200], theta' in
    [-10, 10]; trained on the same box reaching down to z = -100, so that the floor branch -z of l,
    which trajectories from z >= 10 cross when they miss the pad, is inside what the network learns
    (trained on z >= 10 alone it learned a pad that can be flown through from below).
    """
    paper_lo = (-150.0, 10.0, -math.pi, -200.0, -200.0, -10.0)
    hi = (150.0, 150.0, math.pi, 200.0, 200.0, 10.0)
    return NeuralProblem(
        "rocket", Rocket6D(), ROCKET_LAYOUT.pad_target(),
        lo=(-150.0, -100.0, -math.pi, -200.0, -200.0, -10.0), hi=hi, horizon=1.0, mode="liveness",
        verify_lo=paper_lo, verify_hi=hi)'''
assert old_doc in s
s = s.replace(old_doc, new_doc)
a = s.index("#: the shipped rocket network's settings")
b = s.index("#: a small Dubins run")
s = s[:a] + '''#: the shipped rocket network's settings (see leaderboards/rocket/verification.md): 3 x 256 sine
#: layers, batch 8,192, Adam at 1e-4 halved every 3,000 steps, a 4,000-step time curriculum after
#: 200 at t = T, 10,000 steps; the backward pass in float32 (the run was made on a CPU without
#: bfloat16 matrix units, where float32 is faster: bench/RESULTS.md). The value scale is pinned
#: (`auto_value_scale` of this training box), so the fingerprint, which names the checkpoint,
#: does not depend on a CPU's rounding of a mean
ROCKET_CONFIG = TrainConfig(width=256, depth=3, batch_size=8192, learning_rate=1e-4, lr_half_life=3000,
                            pretrain_steps=200, curriculum_steps=4000, steps=10000, seed=0,
                            backward_precision="float32", value_scale=99.6, checkpoint_every=250)

''' + s[b:]
p.write_text(s)
print("switched")

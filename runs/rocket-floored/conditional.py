"""The conditional certificate alone, with more rounds than the report's (3), into a copy of a
verification.json; `hjgym verify-rocket FILE.npz --record OUT ...` then writes the report from it.

    python runs/rocket-floored/conditional.py /tmp/rocket.npz leaderboards/rocket/verification.json \
        /tmp/verification-conditional.json --rounds 8
"""
import argparse
import json
from pathlib import Path

from hjgym.boards.rocket import DT
from hjgym.dynamics import Rocket6D
from hjgym.problems import get_problem
from hjgym.problems.neural import rocket
from hjgym.reach.neural import io as nio
from hjgym.reach.neural.verification import conditional_certificate

ap = argparse.ArgumentParser()
ap.add_argument("value_function")
ap.add_argument("record")
ap.add_argument("out")
ap.add_argument("--rounds", type=int, default=8)
args = ap.parse_args()
vf = nio.load(args.value_function, rocket()).with_level(0.0)
record = json.loads(Path(args.record).read_text())
assert record["fingerprint"] == vf.metadata["fingerprint"], "the record is of another network"
cc = conditional_certificate(vf, Rocket6D(), epsilon=1e-3, beta=1e-16, dt=DT, seed=0,
                             box=get_problem("rocket").verification_box, max_rounds=args.rounds)
print(cc)
record["conditional"] = cc.to_dict()
Path(args.out).write_text(json.dumps(record, indent=1) + "\n")

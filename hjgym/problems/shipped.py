"""Value functions shipped with hjgym: trained weights under ``hjgym/problems/weights``.

``shipped_value_function("rocket")`` loads the rocket's network (trained with
``hjgym train-value rocket``; leaderboards/rocket_verification/ has its record), checks that it
was trained for this version's rocket problem (dynamics, target, domain: the fingerprint), and
by default returns it at its verified level, ``vf.with_level(delta)``, so that filters enforce
the verified reach set {V <= delta}.
"""

from __future__ import annotations

from pathlib import Path

from hjgym.reach.neural import io as nio
from hjgym.reach.neural.value_function import NeuralValueFunction

__all__ = ["WEIGHTS_DIR", "shipped_value_function"]

WEIGHTS_DIR = Path(__file__).parent / "weights"


def shipped_value_function(name: str = "rocket", verified: bool = True) -> NeuralValueFunction:
    """The shipped neural value function ``name``; at its verified level unless ``verified=False``
    (then the raw learned V, level 0)."""
    path = WEIGHTS_DIR / f"{name}.npz"
    from hjgym.problems import get_problem

    problem = get_problem(name, "neural")
    if not path.is_file():
        shipped = sorted(p.stem for p in WEIGHTS_DIR.glob("*.npz"))
        raise FileNotFoundError(f"no shipped weights for the neural problem {name!r} ({path}); shipped: {shipped}. "
                                f"Train them with `hjgym train-value {name}`")
    vf = nio.load(path, problem)
    verification = vf.metadata.get("verification")
    if verified and verification is not None:
        return vf.with_level(verification["delta"])
    return vf.with_level(0.0)

"""The floored rocket problem: train on z in [-100, 150], verify on the paper's [10, 150]."""
import dataclasses

from hjgym.problems.neural import rocket


def floored():
    p = rocket()
    lo = list(p.lo)
    lo[1] = -100.0
    return dataclasses.replace(p, lo=tuple(lo), verify_lo=p.lo, verify_hi=p.hi)

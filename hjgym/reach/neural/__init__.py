"""Neural value functions: DeepReach in JAX, with scenario verification.

* `SineNetwork`: the SIREN MLP, with a fused value-and-input-gradient pass.
* `NeuralValueFunction`: a `ValueFunction` (value, gradient, time derivative by autodiff), with
  the exact boundary form V = l + (T - t) s NN and `with_level` for verified level sets.
* `NeuralProblem`, `TrainConfig`, `train`: the HJI-VI loss, the time curriculum, checkpoints.
* `verify`: scenario optimisation of a learned value function.
* `save` / `load`: files with the problem's fingerprint, like the grid ones.
"""

from hjgym.reach.neural.config import TrainConfig, auto_value_scale
from hjgym.reach.neural.network import SineNetwork
from hjgym.reach.neural.problem import NeuralProblem
from hjgym.reach.neural.training import TrainResult, fingerprint, initial_value_function, train
from hjgym.reach.neural.value_function import NeuralValueFunction

__all__ = ["NeuralProblem", "NeuralValueFunction", "SineNetwork", "TrainConfig", "TrainResult", "auto_value_scale",
           "fingerprint", "initial_value_function", "train"]

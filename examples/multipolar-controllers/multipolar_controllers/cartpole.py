"""Two hand-tuned CartPole controllers, as an engineer's drawer might hold them.

Each maps a batch of raw observations (x, x_dot, theta, theta_dot) to push directions (0 left,
1 right). Tuned on the stock cart-pole; on other masses and pole lengths they work less well, which
is what MULTIPOLAR's theta_agg and residual learn to correct.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from multipolar_cli.zoo.controllers import Controller


def pd(obs: np.ndarray) -> np.ndarray:
    """Push toward where the pole falls: a PD rule on the angle, a weak one on the cart's position."""
    x, x_dot, theta, theta_dot = obs.T
    return (theta + 0.5 * theta_dot + 0.05 * x + 0.1 * x_dot > 0).astype(np.int64)


def energy(obs: np.ndarray) -> np.ndarray:
    """Stronger angular damping, no position term: balances longer poles, drifts off the track."""
    _, _, theta, theta_dot = obs.T
    return (theta + 1.0 * theta_dot > 0).astype(np.int64)


PD = Controller("cartpole-pd", family="cartpole", act=pd, observation_shape=(4,), action_space=spaces.Discrete(2),
                description="PD on the pole angle and cart position, tuned on the stock cart-pole")
ENERGY = Controller("cartpole-damped", family="cartpole", act=energy, observation_shape=(4,),
                    action_space=spaces.Discrete(2), description="angle plus strong angular damping")

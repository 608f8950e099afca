"""SB3's PPO, with stable-baselines 2 PPO2's value loss as an option (the paper's original code ran PPO2).

SB3 (`value_loss="sb3"`):       L_V = mean((V - R)^2), V clipped around the old value if clip_range_vf is set
stable-baselines 2 (`"ppo2"`):  L_V = 0.5 * mean(max((V - R)^2, (V_clip - R)^2)),
                                V_clip = V_old + clip(V - V_old, -eps_vf, eps_vf)

PPO2 clips by default with the policy's clip range (`cliprange_vf=None`); without `clip_range_vf`
the "ppo2" loss is 0.5 * mean((V - R)^2). Both scale the same total loss (policy + vf_coef * L_V +
entropy), so the 0.5 matters through the shared gradient-norm clip. Everything else is SB3's
`PPO.train`, line for line.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO as SB3PPO
from stable_baselines3.common.utils import explained_variance
from torch.nn import functional as F

VALUE_LOSSES = ("sb3", "ppo2")


class PPO(SB3PPO):
    def __init__(self, *args: Any, value_loss: str = "sb3", **kwargs: Any):
        if value_loss not in VALUE_LOSSES:
            raise ValueError(f"value_loss must be one of {VALUE_LOSSES}, got {value_loss!r}")
        self.value_loss = value_loss
        super().__init__(*args, **kwargs)

    def _value_loss(self, values: th.Tensor, old_values: th.Tensor, returns: th.Tensor,
                    clip_vf: float | None) -> th.Tensor:
        clipped = values if clip_vf is None else old_values + th.clamp(values - old_values, -clip_vf, clip_vf)
        if self.value_loss == "sb3":
            return F.mse_loss(returns, clipped)
        return 0.5 * th.max((values - returns) ** 2, (clipped - returns) ** 2).mean()

    def train(self) -> None:
        if self.value_loss == "sb3":  # SB3's own code, untouched
            return super().train()
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        clip_range = self.clip_range(self._current_progress_remaining)
        clip_vf = None if self.clip_range_vf is None else self.clip_range_vf(self._current_progress_remaining)
        entropy_losses, pg_losses, value_losses, clip_fractions, approx_kl_divs = [], [], [], [], []
        continue_training = True
        for _ in range(self.n_epochs):
            approx_kl_divs = []
            for rollout_data in self.rollout_buffer.get(self.batch_size):
                actions = rollout_data.actions
                if isinstance(self.action_space, spaces.Discrete):
                    actions = rollout_data.actions.long().flatten()
                values, log_prob, entropy = self.policy.evaluate_actions(rollout_data.observations, actions)
                values = values.flatten()
                advantages = rollout_data.advantages
                if self.normalize_advantage and len(advantages) > 1:
                    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
                ratio = th.exp(log_prob - rollout_data.old_log_prob)
                policy_loss = -th.min(advantages * ratio,
                                      advantages * th.clamp(ratio, 1 - clip_range, 1 + clip_range)).mean()
                pg_losses.append(policy_loss.item())
                clip_fractions.append(th.mean((th.abs(ratio - 1) > clip_range).float()).item())
                value_loss = self._value_loss(values, rollout_data.old_values, rollout_data.returns, clip_vf)
                value_losses.append(value_loss.item())
                entropy_loss = -th.mean(-log_prob) if entropy is None else -th.mean(entropy)
                entropy_losses.append(entropy_loss.item())
                loss = policy_loss + self.ent_coef * entropy_loss + self.vf_coef * value_loss
                with th.no_grad():
                    log_ratio = log_prob - rollout_data.old_log_prob
                    approx_kl_div = th.mean((th.exp(log_ratio) - 1) - log_ratio).cpu().numpy()
                    approx_kl_divs.append(approx_kl_div)
                if self.target_kl is not None and approx_kl_div > 1.5 * self.target_kl:
                    continue_training = False
                    break
                self.policy.optimizer.zero_grad()
                loss.backward()
                th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
                self.policy.optimizer.step()
            self._n_updates += 1
            if not continue_training:
                break
        self.logger.record("train/entropy_loss", np.mean(entropy_losses))
        self.logger.record("train/policy_gradient_loss", np.mean(pg_losses))
        self.logger.record("train/value_loss", np.mean(value_losses))
        self.logger.record("train/approx_kl", np.mean(approx_kl_divs))
        self.logger.record("train/clip_fraction", np.mean(clip_fractions))
        self.logger.record("train/loss", loss.item())
        self.logger.record("train/explained_variance", explained_variance(self.rollout_buffer.values.flatten(),
                                                                          self.rollout_buffer.returns.flatten()))
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

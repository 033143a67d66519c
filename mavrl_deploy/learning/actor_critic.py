"""The PPO actor-critic on [z_t, x_t] (paper §IV; the reference's pi [256,256], vf [512,512], ReLU, tanh mean)."""

from __future__ import annotations

from typing import Any

import torch
from stable_baselines3.common.policies import ActorCriticPolicy
from torch import nn

# Physical action = tanh(mean) * ACT_MAX: body(heading)-frame ax, ay, az (m/s^2) and yaw rate (rad/s)
# (paper §III; the reference's act_max).
ACT_MAX = (4.0, 4.0, 1.0, 0.6)
Z_DIM = 256
STATE_DIM = 7
OBS_DIM = Z_DIM + STATE_DIM
ACT_DIM = 4
PI_HIDDEN = (256, 256)
VF_HIDDEN = (512, 512)
LOG_STD_INIT = -0.5


class MavrlActorCriticPolicy(ActorCriticPolicy):
    """SB3 ActorCriticPolicy whose Gaussian mean is tanh-squashed into [-1, 1] (the reference's "tanh on the mean").

    The exploration noise (state-independent log std, initialised at -0.5) is added around the squashed
    mean; SB3 clips the sampled action to the Box [-1, 1] before the env sees it.
    """

    def __init__(self, observation_space: Any, action_space: Any, lr_schedule: Any, **kwargs: Any):
        kwargs.setdefault("net_arch", {"pi": list(PI_HIDDEN), "vf": list(VF_HIDDEN)})
        kwargs.setdefault("activation_fn", nn.ReLU)
        kwargs.setdefault("log_std_init", LOG_STD_INIT)
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)

    def _get_action_dist_from_latent(self, latent_pi: torch.Tensor):  # noqa: ANN202 - SB3 Distribution
        mean_actions = torch.tanh(self.action_net(latent_pi))
        return self.action_dist.proba_distribution(mean_actions, self.log_std)

    def actor_mean(self, obs: torch.Tensor) -> torch.Tensor:
        """(B, 263) -> (B, 4): the deterministic action tanh(mean) in [-1, 1]."""
        features = self.extract_features(obs, self.pi_features_extractor)
        return torch.tanh(self.action_net(self.mlp_extractor.forward_actor(features)))


class DeterministicActor(nn.Module):
    """The policy's deterministic path as a plain module (what export traces): obs (B,263) -> tanh(mean) (B,4)."""

    def __init__(self, obs_dim: int = OBS_DIM, act_dim: int = ACT_DIM, hidden: tuple[int, ...] = PI_HIDDEN):
        super().__init__()
        self.obs_dim, self.act_dim, self.hidden = int(obs_dim), int(act_dim), tuple(int(h) for h in hidden)
        layers: list[nn.Module] = []
        n = self.obs_dim
        for width in self.hidden:
            layers += [nn.Linear(n, width), nn.ReLU()]
            n = width
        self.pi_net = nn.Sequential(*layers)
        self.action_net = nn.Linear(n, self.act_dim)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.action_net(self.pi_net(obs)))

    def actor_mean(self, obs: torch.Tensor) -> torch.Tensor:
        """Same as forward: (B, 263) -> (B, 4) in [-1, 1]."""
        return self.forward(obs)

    @classmethod
    def from_policy(cls, policy: MavrlActorCriticPolicy) -> DeterministicActor:
        """Copy the actor weights (flatten extractor -> pi MLP -> action_net) out of a trained SB3 policy."""
        linears = [m for m in policy.mlp_extractor.policy_net if isinstance(m, nn.Linear)]
        obs_dim = linears[0].in_features if linears else policy.action_net.in_features
        actor = cls(obs_dim, policy.action_net.out_features, tuple(m.out_features for m in linears))
        actor.pi_net.load_state_dict(policy.mlp_extractor.policy_net.state_dict())
        actor.action_net.load_state_dict(policy.action_net.state_dict())
        return actor.float().eval()


def actor_mean(actor: nn.Module, obs: torch.Tensor) -> torch.Tensor:
    """Deterministic action in [-1, 1] from a DeterministicActor or a MavrlActorCriticPolicy."""
    return actor.actor_mean(obs)


def scale_action(action_unit: Any) -> Any:
    """Unit action in [-1, 1] (..., 4) -> physical (ax, ay, az m/s^2, yaw rate rad/s) = action * ACT_MAX."""
    import numpy as np

    return np.asarray(action_unit, dtype=np.float64) * np.asarray(ACT_MAX)

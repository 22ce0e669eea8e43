"""The stable-baselines3 side of the Q-network: the set encoder as a features extractor.

SB3's DQN builds ``QNetwork = q_net(features_extractor(obs))``; with this extractor the
features are the max-pooled belief embedding ``o_bar`` of Fig. CLFArch and ``net_arch`` is the
Q head.  `network.sb3_state_to_qnet` maps the trained weights onto `network.SetQNet`.
"""
from __future__ import annotations

import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from .network import mlp


class SetFeaturesExtractor(BaseFeaturesExtractor):
    """(B, N, d) particle subsets -> (B, latent): shared per-particle MLP, max over N."""

    def __init__(self, observation_space, enc_hidden=(32, 32), latent: int = 8):
        super().__init__(observation_space, features_dim=int(latent))
        self.encoder = mlp(observation_space.shape[-1], enc_hidden, latent)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.encoder(observations).amax(dim=-2)

"""Hybrid Internal Model actor-critic (torch), with HIMLoco's state-dict layout:

    std                              [12] action noise std
    estimator.encoder.{0,2,4}        Linear(H*N, 128) ELU Linear(128, 64) ELU Linear(64, 19)
    estimator.target.{0,2,4}         Linear(N, 128) ELU Linear(128, 64) ELU Linear(64, 16)
    estimator.proto.weight           [32, 16] prototypes
    actor.{0,2,4,6}                  Linear(N + 19, a0) ELU ... Linear(a2, 12)
    critic.{0,2,4,6}                 Linear(P, c0) ELU ... Linear(c2, 1)

The estimator's velocity (3) is trained on the next step's body velocity x 2; its latent (16,
L2-normalised) by swapped prediction against the target encoder of the next step's observation
over learnt prototypes (SwAV: Sinkhorn-Knopp assignments). Written from HIMLoco's paper.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

VEL_DIM = 3
LATENT_DIM = 16


def mlp(dims, act_last=False):
    layers = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2 or act_last:
            layers.append(nn.ELU())
    return nn.Sequential(*layers)


class Estimator(nn.Module):
    def __init__(self, obs_dim, history_len, hidden=(128, 64), num_prototypes=32,
                 temperature=3.0, sinkhorn_eps=0.05, sinkhorn_iters=3):
        super().__init__()
        self.encoder = mlp([obs_dim * history_len, *hidden, VEL_DIM + LATENT_DIM])
        self.target = mlp([obs_dim, *hidden, LATENT_DIM])
        self.proto = nn.Linear(LATENT_DIM, num_prototypes, bias=False)
        self.temperature = temperature
        self.eps = sinkhorn_eps
        self.iters = sinkhorn_iters

    def forward(self, obs_history):
        out = self.encoder(obs_history)
        vel = out[..., :VEL_DIM]
        z = F.normalize(out[..., VEL_DIM:], dim=-1, eps=1e-12)
        return vel, z

    @torch.no_grad()
    def sinkhorn(self, scores):
        q = torch.exp(scores / self.eps).t()  # prototypes x batch
        q /= q.sum()
        k, b = q.shape
        for _ in range(self.iters):
            q /= q.sum(dim=1, keepdim=True)
            q /= k
            q /= q.sum(dim=0, keepdim=True)
            q /= b
        return (q * b).t()

    def loss(self, obs_history, next_obs, next_vel):
        vel, z_s = self.forward(obs_history)
        z_t = F.normalize(self.target(next_obs), dim=-1, eps=1e-12)
        with torch.no_grad():
            w = F.normalize(self.proto.weight.data, dim=-1)
            self.proto.weight.copy_(w)
        s_s = self.proto(z_s)
        s_t = self.proto(z_t)
        q_s = self.sinkhorn(s_s.detach())
        q_t = self.sinkhorn(s_t.detach())
        p_s = F.log_softmax(s_s / self.temperature, dim=-1)
        p_t = F.log_softmax(s_t / self.temperature, dim=-1)
        swap = -0.5 * ((q_s * p_t).sum(-1) + (q_t * p_s).sum(-1)).mean()
        vel_loss = F.mse_loss(vel, next_vel)
        return vel_loss, swap


class HIMActorCritic(nn.Module):
    def __init__(self, obs_dim=46, history_len=6, num_critic_obs=131, num_actions=12,
                 actor_hidden=(128, 64, 32), critic_hidden=(128, 64, 32), init_std=0.6,
                 estimator_kw=None):
        super().__init__()
        self.obs_dim = obs_dim
        self.history_len = history_len
        self.std = nn.Parameter(init_std * torch.ones(num_actions))
        self.estimator = Estimator(obs_dim, history_len, **(estimator_kw or {}))
        self.actor = mlp([obs_dim + VEL_DIM + LATENT_DIM, *actor_hidden, num_actions])
        self.critic = mlp([num_critic_obs, *critic_hidden, 1])
        # small last actor layer: start near the default pose
        with torch.no_grad():
            self.actor[-1].weight.mul_(0.1)
            self.actor[-1].bias.zero_()

    def actor_input(self, obs_history):
        with torch.no_grad():
            vel, z = self.estimator(obs_history)
        return torch.cat([obs_history[..., :self.obs_dim], vel, z], -1)

    def act_mean(self, obs_history):
        return self.actor(self.actor_input(obs_history))

    def distribution(self, obs_history):
        mean = self.act_mean(obs_history)
        return torch.distributions.Normal(mean, self.std.clamp_min(0.05).expand_as(mean))

    def value(self, critic_obs):
        return self.critic(critic_obs).squeeze(-1)

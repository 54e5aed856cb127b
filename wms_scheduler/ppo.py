"""PPO-clip for (multi-)discrete actions with invalid-action masking (paper section III-B).

The agent is environment-agnostic: it sees float observations (N, D), per-dimension
action masks (N, len(nvec), max(nvec)) and rewards (N,), and returns actions (N, len(nvec)).
For the warehouse, nvec = [3] * K: per robot idle / storage / retrieval. A robot that is
busy has only "idle" allowed, so its log-probability is 0 and its entropy 0: log-probs and
entropy sum over the robots that can act.

Two networks (PPOConfig.network). "mlp" is Table I: the whole observation in, K x 3 logits
out, so its shapes are those of one fleet size. "per_robot" shares its weights over robots
(a Deep Sets / PointNet-style layer): the observation is G global values then K blocks of
F values, one per robot; each robot's logits come from its own block, the global values
and a mean and max pooled summary of the fleet, the value from the global values and the
pooled summary. No shape depends on K, so one model acts on any fleet size and
warehouses of different fleets can average their weights (FedAvg).

Reads against Alg. 1 and CleanRL's ppo.py: rollout (Alg. 1 lines 3-5), GAE (line 6),
clipped surrogate eqs 13-14 (line 7), value regression eq 15 (line 8).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

from .observation import PER_ROBOT_FEATURES

NETWORKS = ("mlp", "per_robot")


@dataclass
class PPOConfig:
    """Hyperparameters. Table I of the paper where it gives one; the rest are CleanRL's
    and stable-baselines3's usual defaults."""

    learning_rate: float = 1e-4
    """Adam step size (Table I)"""
    minibatch_size: int = 20
    """samples per gradient step (Table I, "batch size")"""
    gamma: float = 0.995
    """discount factor (Table I)"""
    clip_coef: float = 0.1
    """epsilon of the clipped surrogate, eq 13 (Table I)"""
    hidden: tuple[int, ...] = (128, 128, 128)
    """tanh layers of the policy and of the value network (Table I)"""
    rollout_steps: int = 256
    """steps per parallel environment between updates (|D_m| / N in Alg. 1 line 5)"""
    update_epochs: int = 4
    """passes over each rollout"""
    gae_lambda: float = 0.95
    """lambda of generalised advantage estimation"""
    norm_adv: bool = True
    """normalise advantages per minibatch"""
    clip_vloss: bool = True
    """clip the value update around the old value, with clip_coef"""
    ent_coef: float = 0.01
    """entropy bonus"""
    vf_coef: float = 0.5
    """weight of the value loss"""
    max_grad_norm: float = 0.5
    """gradient clipping"""
    anneal_lr: bool = False
    """linearly anneal the learning rate to 0 over `total_updates`"""
    norm_obs: bool = True
    """running mean/std normalisation of observations (saved with the model)"""
    norm_reward: bool = True
    """divide rewards by the running std of the discounted return, so the value targets
    stay near 1 whatever the reward's scale (eq 11 gives returns of hundreds, whose value
    gradients would otherwise swamp the policy's under the shared gradient clipping)"""
    seed: int = 0
    """seeds the weights, the action sampling and the minibatch shuffling"""
    network: str = "mlp"
    """"mlp": Table I, shapes fixed by the fleet size; "per_robot": weights shared over
    robots, any fleet size (the first hidden layer embeds each robot, the rest act on the
    embedding and the fleet's pooled summary)"""
    robot_features: int = PER_ROBOT_FEATURES
    """per_robot: values per robot at the observation's end (the values before the
    K = len(nvec) robot blocks are global); the default is the warehouse's "per_robot"
    observation's"""

    def __post_init__(self):
        self.hidden = tuple(self.hidden)
        if self.network not in NETWORKS:
            raise ValueError(f"ppo.network: {self.network!r}: expected one of "
                             f"{', '.join(NETWORKS)}")
        checks = {"learning_rate": self.learning_rate > 0,
                  "minibatch_size": self.minibatch_size >= 1,
                  "gamma": 0 < self.gamma <= 1, "clip_coef": self.clip_coef > 0,
                  "rollout_steps": self.rollout_steps >= 1,
                  "update_epochs": self.update_epochs >= 1,
                  "gae_lambda": 0 <= self.gae_lambda <= 1, "hidden": len(self.hidden) >= 1,
                  "robot_features": self.robot_features >= 1}
        for key, ok in checks.items():
            if not ok:
                raise ValueError(f"ppo.{key}: {getattr(self, key)!r}: out of range")


class RunningMeanStd:
    """Running mean and variance (parallel algorithm of Chan et al.), float64."""

    def __init__(self, shape: tuple[int, ...], epsilon: float = 1e-4):
        self.mean = np.zeros(shape)
        self.var = np.ones(shape)
        self.count = epsilon

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64).reshape(-1, *self.mean.shape)
        batch_mean, batch_var, n = x.mean(0), x.var(0), x.shape[0]
        delta = batch_mean - self.mean
        total = self.count + n
        self.mean = self.mean + delta * n / total
        m2 = self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        self.var = m2 / total
        self.count = total

    def normalize(self, x: np.ndarray, clip: float = 10.0) -> np.ndarray:
        return np.clip((x - self.mean) / np.sqrt(self.var + 1e-8), -clip, clip).astype(np.float32)

    def state_dict(self) -> dict:
        return {"mean": self.mean.copy(), "var": self.var.copy(), "count": self.count}

    def load_state_dict(self, d: dict) -> None:
        self.mean, self.var, self.count = np.array(d["mean"]), np.array(d["var"]), float(d["count"])


class BlockNormalizer:
    """Running statistics of observations made of G global values and K blocks of F values:
    the global values per dimension, the blocks per feature over every robot, so neither
    the statistics nor their shapes depend on K."""

    def __init__(self, n_global: int, n_block: int):
        self.n_global, self.n_block = n_global, n_block
        self.global_rms = RunningMeanStd((n_global,))
        self.block_rms = RunningMeanStd((n_block,))

    def update(self, x: np.ndarray) -> None:
        self.global_rms.update(x[:, :self.n_global])
        self.block_rms.update(x[:, self.n_global:])   # reshaped to (N K, F) rows

    def normalize(self, x: np.ndarray, clip: float = 10.0) -> np.ndarray:
        blocks = x[:, self.n_global:].reshape(len(x), -1, self.n_block)
        return np.concatenate([self.global_rms.normalize(x[:, :self.n_global], clip),
                               self.block_rms.normalize(blocks, clip).reshape(len(x), -1)], 1)

    def state_dict(self) -> dict:
        return {"global": self.global_rms.state_dict(), "block": self.block_rms.state_dict()}

    def load_state_dict(self, d: dict) -> None:
        self.global_rms.load_state_dict(d["global"])
        self.block_rms.load_state_dict(d["block"])


def _mlp(sizes: list[int], out: int, out_gain: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [_init(nn.Linear(a, b), np.sqrt(2)), nn.Tanh()]
    layers.append(_init(nn.Linear(sizes[-1], out), out_gain))
    return nn.Sequential(*layers)


def _init(layer: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.constant_(layer.bias, 0.0)
    return layer


class ActorCritic(nn.Module):
    """Table I: policy obs -> 128 tanh x3 -> logits; value obs -> 128 tanh x3 -> linear 1."""

    def __init__(self, obs_dim: int, nvec: list[int], hidden: tuple[int, ...]):
        super().__init__()
        self.nvec = list(nvec)
        self.width = max(self.nvec)
        self.policy = _mlp([obs_dim, *hidden], len(self.nvec) * self.width, 0.01)
        self.value = _mlp([obs_dim, *hidden], 1, 1.0)
        # padding of dimensions with fewer choices than the widest one is never allowed
        pad = torch.zeros(len(self.nvec), self.width, dtype=torch.bool)
        for i, n in enumerate(self.nvec):
            pad[i, :n] = True
        self.register_buffer("valid", pad)

    def dist(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Masked log-probabilities (B, dims, width)."""
        logits = self.policy(obs).view(-1, len(self.nvec), self.width)
        return torch.log_softmax(logits.masked_fill(~(mask & self.valid), -1e9), dim=-1)

    def evaluate(self, obs, mask, action):
        """log pi(a|s) summed over dimensions, entropy summed likewise, V(s)."""
        logp_all = self.dist(obs, mask)
        logp = logp_all.gather(-1, action.unsqueeze(-1)).squeeze(-1).sum(-1)
        entropy = -(logp_all.exp() * logp_all).sum(-1).sum(-1)
        return logp, entropy, self.value(obs).squeeze(-1)


class _PooledRobots(nn.Module):
    """Shared over robots: embed [global, robot k] with one tanh layer, pool the embeddings
    (mean and max over robots), then an MLP, per robot (`per_robot_out`: on [embedding k,
    mean, max], (B, K, out)) or for the fleet (on [global, mean, max], (B, out))."""

    def __init__(self, n_global: int, n_robot: int, hidden: tuple[int, ...], out: int,
                 out_gain: float, per_robot_out: bool):
        super().__init__()
        self.n_global, self.n_robot, self.per_robot_out = n_global, n_robot, per_robot_out
        self.embed = _init(nn.Linear(n_global + n_robot, hidden[0]), np.sqrt(2))
        width = 3 * hidden[0] if per_robot_out else n_global + 2 * hidden[0]
        self.head = _mlp([width, *hidden[1:]], out, out_gain)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        g = obs[:, :self.n_global]
        robots = obs[:, self.n_global:].reshape(len(obs), -1, self.n_robot)
        k = robots.shape[1]
        e = torch.tanh(self.embed(torch.cat([g.unsqueeze(1).expand(-1, k, -1), robots], -1)))
        mean, top = e.mean(1), e.amax(1)
        if self.per_robot_out:
            fleet = torch.cat([mean, top], -1).unsqueeze(1).expand(-1, k, -1)
            return self.head(torch.cat([e, fleet], -1))
        return self.head(torch.cat([g, mean, top], -1))


class PerRobotActorCritic(nn.Module):
    """The "per_robot" network: policy and value are separate (as in Table I), each a
    _PooledRobots; the same interface as ActorCritic, with K read from the observation."""

    def __init__(self, n_global: int, n_robot: int, choices: int, hidden: tuple[int, ...]):
        super().__init__()
        self.n_global, self.n_robot, self.width = n_global, n_robot, choices
        self.policy = _PooledRobots(n_global, n_robot, hidden, choices, 0.01, True)
        self.value = _PooledRobots(n_global, n_robot, hidden, 1, 1.0, False)
        # every robot has all choices; (1, width) broadcasts over any K
        self.register_buffer("valid", torch.ones(1, choices, dtype=torch.bool))

    def dist(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        logits = self.policy(obs)
        return torch.log_softmax(logits.masked_fill(~(mask & self.valid), -1e9), dim=-1)

    evaluate = ActorCritic.evaluate   # the same sums over robots, on this dist and value


@dataclass
class Rollout:
    obs: list = field(default_factory=list)
    mask: list = field(default_factory=list)
    action: list = field(default_factory=list)
    logp: list = field(default_factory=list)
    value: list = field(default_factory=list)
    reward: list = field(default_factory=list)
    done: list = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.reward)


class PPO:
    """act() each step, record() its outcome; update() when `ready`. Deterministic for a
    seed on a given number of torch threads."""

    def __init__(self, obs_dim: int, nvec: list[int], config: PPOConfig | None = None):
        self.config = config or PPOConfig()
        c = self.config
        self.obs_dim, self.nvec = obs_dim, list(nvec)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(c.seed)
            if c.network == "per_robot":
                self.net = _per_robot_net(obs_dim, self.nvec, c)
            else:
                self.net = ActorCritic(obs_dim, self.nvec, c.hidden)
        # fused: one kernel for all parameters, a third faster on CPU for these small nets
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=c.learning_rate, eps=1e-5,
                                          fused=True)
        if c.network == "per_robot":
            self.obs_rms = BlockNormalizer(self.net.n_global, self.net.n_robot)
        else:
            self.obs_rms = RunningMeanStd((obs_dim,))
        self.return_rms = RunningMeanStd(())
        self.returns: np.ndarray | None = None   # running discounted return per environment
        self.sample_gen = torch.Generator().manual_seed(c.seed + 1)
        self.shuffle_rng = np.random.default_rng(c.seed + 2)
        self.rollout = Rollout()
        self.updates = 0
        self.steps = 0
        self.total_updates: int | None = None
        self._pending: tuple | None = None

    # Acting -----------------------------------------------------------------------
    @property
    def architecture_id(self) -> str:
        """What two agents must share to average their weights. per_robot: not K."""
        hidden = "x".join(map(str, self.config.hidden))
        if self.config.network == "per_robot":
            return (f"ppo-per-robot-v1:global={self.net.n_global}:robot={self.net.n_robot}:"
                    f"choices={self.net.width}:h={hidden}")
        return f"ppo-mlp-v1:obs={self.obs_dim}:nvec={','.join(map(str, self.nvec))}:h={hidden}"

    def fits(self, obs_dim: int, dims: int) -> bool:
        """Whether this agent acts on observations of obs_dim values with `dims` action
        dimensions (robots): mlp only on its own, per_robot on any K."""
        if self.config.network == "per_robot":
            return obs_dim == self.net.n_global + self.net.n_robot * dims
        return obs_dim == self.obs_dim and dims == len(self.nvec)

    def full_mask(self, n: int, dims: int | None = None) -> np.ndarray:
        """Everything allowed, (n, dims, width); dims: per_robot's K (default len(nvec))."""
        valid = self.net.valid.numpy()
        if self.config.network == "per_robot":
            valid = np.repeat(valid, len(self.nvec) if dims is None else dims, axis=0)
        return np.repeat(valid[None], n, axis=0)

    def _obs(self, obs: np.ndarray, learn: bool) -> torch.Tensor:
        obs = np.asarray(obs, np.float32)
        if self.config.network == "per_robot":
            g, f = self.net.n_global, self.net.n_robot
            if obs.ndim != 2 or obs.shape[1] < g + f or (obs.shape[1] - g) % f:
                raise ValueError(f"observation shape {obs.shape}: expected (N, {g} + {f} K) "
                                 "for K >= 1 robots")
        elif obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(f"observation shape {obs.shape}: expected (N, {self.obs_dim})")
        if self.config.norm_obs:
            if learn:
                self.obs_rms.update(obs)
            obs = self.obs_rms.normalize(obs)
        return torch.as_tensor(obs)

    @torch.no_grad()
    def act(self, obs: np.ndarray, mask: np.ndarray | None = None, learn: bool = True,
            deterministic: bool = False) -> np.ndarray:
        """Actions (N, dims) for observations (N, D); with learn, the step is kept for update()."""
        x = self._obs(obs, learn)
        dims = self._dims(x)
        m = torch.as_tensor(np.asarray(self.full_mask(len(x), dims) if mask is None else mask,
                                       bool))
        want = (len(x), dims, self.net.width)
        if self.config.network == "per_robot" and tuple(m.shape) != want:
            raise ValueError(f"mask shape {tuple(m.shape)}: expected {want}")
        logp_all = self.net.dist(x, m)
        if deterministic:
            action = logp_all.argmax(-1)
        else:  # Gumbel-max sampling with the agent's own generator
            u = torch.rand(logp_all.shape, generator=self.sample_gen).clamp_(1e-12, 1.0)
            action = (logp_all - torch.log(-torch.log(u))).argmax(-1)
        if learn:
            logp = logp_all.gather(-1, action.unsqueeze(-1)).squeeze(-1).sum(-1)
            self._pending = (x, m, action, logp, self.net.value(x).squeeze(-1))
        return action.numpy()

    def _dims(self, x: torch.Tensor) -> int:
        """Action dimensions of observations x: per_robot's K, else len(nvec)."""
        if self.config.network == "per_robot":
            return (x.shape[1] - self.net.n_global) // self.net.n_robot
        return len(self.nvec)

    def record(self, reward: np.ndarray, terminated: np.ndarray, truncated: np.ndarray,
               final_obs: np.ndarray | None = None) -> None:
        """The outcome of the last act(). At a truncation (time limit) the value of the final
        observation is bootstrapped into the reward, as if the episode went on."""
        x, m, action, logp, value = self._pending
        self._pending = None
        truncated = np.asarray(truncated, bool) & ~np.asarray(terminated, bool)
        ended = np.asarray(terminated, bool) | truncated
        reward = np.asarray(reward, np.float64)
        if self.config.norm_reward:
            if self.returns is None:
                self.returns = np.zeros(len(reward))
            self.returns = self.returns * self.config.gamma + reward
            self.return_rms.update(self.returns)
            self.returns[ended] = 0.0
            reward = reward / np.sqrt(self.return_rms.var + 1e-8)
        reward = torch.as_tensor(reward.astype(np.float32))
        if truncated.any() and final_obs is not None:
            with torch.no_grad():
                fin = self._obs(np.asarray(final_obs)[truncated], learn=False)
                bootstrap = self.config.gamma * self.net.value(fin).squeeze(-1)
                reward[torch.as_tensor(truncated)] += bootstrap
        done = torch.as_tensor(ended, dtype=torch.float32)
        r = self.rollout
        for lst, v in ((r.obs, x), (r.mask, m), (r.action, action), (r.logp, logp),
                       (r.value, value), (r.reward, reward), (r.done, done)):
            lst.append(v)
        self.steps += len(reward)

    @property
    def ready(self) -> bool:
        return len(self.rollout) >= self.config.rollout_steps

    # Learning ---------------------------------------------------------------------
    def update(self, next_obs: np.ndarray) -> dict:
        """One PPO update on the collected rollout; next_obs bootstraps its last step."""
        c, r = self.config, self.rollout
        if c.anneal_lr and self.total_updates:
            frac = 1.0 - self.updates / self.total_updates
            self.optimizer.param_groups[0]["lr"] = frac * c.learning_rate
        obs, mask, action = torch.stack(r.obs), torch.stack(r.mask), torch.stack(r.action)
        logp, value = torch.stack(r.logp), torch.stack(r.value)
        reward, done = torch.stack(r.reward), torch.stack(r.done)
        steps = len(r)
        # GAE (Alg. 1 line 6)
        with torch.no_grad():
            next_value = self.net.value(self._obs(next_obs, learn=False)).squeeze(-1)
            adv = torch.zeros_like(reward)
            last = torch.zeros_like(next_value)
            for t in reversed(range(steps)):
                nxt = next_value if t == steps - 1 else value[t + 1]
                live = 1.0 - done[t]
                delta = reward[t] + c.gamma * nxt * live - value[t]
                last = delta + c.gamma * c.gae_lambda * live * last
                adv[t] = last
            ret = adv + value
        # flatten the (steps, N) batch
        b_obs, b_mask = obs.flatten(0, 1), mask.flatten(0, 1)
        b_action, b_logp = action.flatten(0, 1), logp.flatten(0, 1)
        b_adv, b_ret, b_value = adv.flatten(), ret.flatten(), value.flatten()
        size = len(b_adv)
        stats = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "approx_kl": 0.0,
                 "clip_frac": 0.0}
        n_mb = 0
        for _ in range(c.update_epochs):
            order = self.shuffle_rng.permutation(size)
            for start in range(0, size, c.minibatch_size):
                mb = torch.as_tensor(order[start:start + c.minibatch_size])
                new_logp, entropy, new_value = self.net.evaluate(b_obs[mb], b_mask[mb],
                                                                 b_action[mb])
                log_ratio = new_logp - b_logp[mb]
                ratio = log_ratio.exp()
                mb_adv = b_adv[mb]
                if c.norm_adv and len(mb) > 1:
                    mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
                # clipped surrogate, eqs 13-14 (maximised, so its negative is minimised)
                pg_loss = torch.max(-mb_adv * ratio,
                                    -mb_adv * ratio.clamp(1 - c.clip_coef, 1 + c.clip_coef)).mean()
                # value regression, eq 15
                if c.clip_vloss:
                    clipped = b_value[mb] + (new_value - b_value[mb]).clamp(-c.clip_coef,
                                                                           c.clip_coef)
                    v_loss = 0.5 * torch.max((new_value - b_ret[mb]) ** 2,
                                             (clipped - b_ret[mb]) ** 2).mean()
                else:
                    v_loss = 0.5 * ((new_value - b_ret[mb]) ** 2).mean()
                loss = pg_loss - c.ent_coef * entropy.mean() + c.vf_coef * v_loss
                self.optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(self.net.parameters(), c.max_grad_norm)
                self.optimizer.step()
                with torch.no_grad():
                    stats["policy_loss"] += pg_loss.item()
                    stats["value_loss"] += v_loss.item()
                    stats["entropy"] += entropy.mean().item()
                    stats["approx_kl"] += ((ratio - 1) - log_ratio).mean().item()
                    stats["clip_frac"] += ((ratio - 1).abs() > c.clip_coef).float().mean().item()
                n_mb += 1
        self.rollout = Rollout()
        self.updates += 1
        return {k: v / max(n_mb, 1) for k, v in stats.items()}

    # Saving -----------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything a resumed run needs to go on exactly as if never stopped."""
        return {
            "architecture_id": self.architecture_id,
            "config": asdict(self.config),
            "obs_dim": self.obs_dim, "nvec": self.nvec,
            "net": self.net.state_dict(), "optimizer": self.optimizer.state_dict(),
            "obs_rms": self.obs_rms.state_dict(), "return_rms": self.return_rms.state_dict(),
            "returns": None if self.returns is None else self.returns.copy(),
            "sample_gen": self.sample_gen.get_state(),
            "shuffle_rng": self.shuffle_rng.bit_generator.state,
            "updates": self.updates, "steps": self.steps, "total_updates": self.total_updates,
            "rollout": asdict(self.rollout),
        }

    def load_state_dict(self, d: dict) -> None:
        if d.get("architecture_id") != self.architecture_id:
            raise ValueError(f"checkpoint architecture {d.get('architecture_id')!r} does not "
                             f"match this agent's {self.architecture_id!r}")
        self.net.load_state_dict(d["net"])
        self.optimizer.load_state_dict(d["optimizer"])
        self.obs_rms.load_state_dict(d["obs_rms"])
        self.return_rms.load_state_dict(d["return_rms"])
        self.returns = None if d["returns"] is None else np.array(d["returns"])
        self.sample_gen.set_state(d["sample_gen"])
        self.shuffle_rng.bit_generator.state = d["shuffle_rng"]
        self.updates, self.steps = d["updates"], d["steps"]
        self.total_updates = d["total_updates"]
        self.rollout = Rollout(**d["rollout"])

    @classmethod
    def from_state_dict(cls, d: dict) -> PPO:
        agent = cls(d["obs_dim"], d["nvec"], PPOConfig(**d["config"]))
        agent.load_state_dict(d)
        return agent


def _per_robot_net(obs_dim: int, nvec: list[int], c: PPOConfig) -> PerRobotActorCritic:
    k, f = len(nvec), c.robot_features
    if len(set(nvec)) != 1:
        raise ValueError(f"nvec {nvec}: the per_robot network needs one choice count for "
                         "every robot (its weights are shared)")
    if obs_dim - f * k < 0:
        raise ValueError(f"observation of {obs_dim} values: too few for {k} robots of "
                         f"{f} features (ppo.robot_features) for the per_robot network")
    return PerRobotActorCritic(obs_dim - f * k, f, nvec[0], c.hidden)

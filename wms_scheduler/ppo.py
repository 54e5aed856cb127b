"""PPO-clip for (multi-)discrete actions with invalid-action masking (paper section III-B).

The agent is environment-agnostic: it sees float observations (N, D), per-dimension
action masks (N, dims, width) and rewards (N,), and returns actions (N, dims). For the
warehouse, dims = K robots of 3 choices each: idle / storage / retrieval. The network
(PPOConfig.network, networks.py) owns every shape question; the normalisers are in
normalize.py.

What happens to a sample, in order:
1. act(obs, mask): the observation is normalised by running statistics (updated while
   learning), the network gives masked log-probabilities, an action is drawn (Gumbel-max
   with the agent's own generator); obs, mask, action, its log-prob and V(obs) are kept.
2. record(reward, terminated, truncated, final_obs): the raw reward is kept with the
   running std of the discounted return at that step and, at a time limit, V(final obs)
   (taken now, as the observation statistics move on).
3. update(next_obs), once rollout_steps steps are in (Alg. 1 lines 6-8): rewards are
   divided by their step's return std, a time-limited step gets + gamma V(final obs), GAE
   gives advantages and returns (V(next_obs) bootstraps the last step), the (steps, N)
   batch is flattened, then update_epochs passes over shuffled minibatches each take one
   Adam step on the clipped surrogate (eqs 13-14), the clipped value loss (eq 15) and the
   entropy bonus, with per-minibatch advantage normalisation and gradient clipping.

Reads against Alg. 1 and CleanRL's ppo.py: rollout (Alg. 1 lines 3-5), GAE (line 6),
clipped surrogate eqs 13-14 (line 7), value regression eq 15 (line 8).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

from sim_warehouse.state_file import rng_state, set_rng_state

from .networks import NETWORKS
from .normalize import RunningMeanStd
from .ppo_config import PPOConfig


@dataclass
class RolloutBuffer:
    """The steps collected for the next update: one list entry per step, each over the N
    environments."""

    obs: list = field(default_factory=list)
    """normalised observations (N, D)"""
    mask: list = field(default_factory=list)
    action: list = field(default_factory=list)
    logp: list = field(default_factory=list)
    value: list = field(default_factory=list)
    reward: list = field(default_factory=list)
    """raw rewards (N,), float64: update() scales them"""
    return_std: list = field(default_factory=list)
    """running std of the discounted return after the step (1.0 without norm_reward)"""
    final_value: list = field(default_factory=list)
    """V(final observation) where the step hit a time limit, else 0 (N,)"""
    time_limit: list = field(default_factory=list)
    """where the step hit a time limit and final_value counts (N,), bool"""
    done: list = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.reward)


def gae(reward: torch.Tensor, value: torch.Tensor, done: torch.Tensor,
        next_value: torch.Tensor, gamma: float, lam: float) -> torch.Tensor:
    """Generalised advantage estimates (steps, N) of a rollout; next_value bootstraps
    its last step, done (1.0 where an episode ended at the step) cuts the sums."""
    steps = len(reward)
    adv = torch.zeros_like(reward)
    last = torch.zeros_like(next_value)
    for t in reversed(range(steps)):
        nxt = next_value if t == steps - 1 else value[t + 1]
        live = 1.0 - done[t]
        delta = reward[t] + gamma * nxt * live - value[t]
        last = delta + gamma * lam * live * last
        adv[t] = last
    return adv


class PPO:
    """act() each step, record() its outcome; update() when `ready`. Deterministic for a
    seed on a given number of torch threads."""

    def __init__(self, obs_dim: int, nvec: list[int], config: PPOConfig | None = None):
        self.config = config or PPOConfig()
        c = self.config
        self.obs_dim, self.nvec = obs_dim, list(nvec)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(c.seed)
            self.net = NETWORKS[c.network].build(obs_dim, self.nvec, hidden=c.hidden,
                                                 robot_features=c.robot_features)
        # fused: one kernel for all parameters, a third faster on CPU for these small nets
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=c.learning_rate, eps=1e-5,
                                          fused=True)
        self.obs_rms = self.net.make_normalizer()
        self.return_rms = RunningMeanStd(())
        self.returns: np.ndarray | None = None   # running discounted return per environment
        self.sample_gen = torch.Generator().manual_seed(c.seed + 1)
        self.shuffle_rng = np.random.default_rng(c.seed + 2)
        self.rollout = RolloutBuffer()
        self.updates = 0
        self.steps = 0
        self.total_updates: int | None = None
        self._pending: tuple | None = None

    # Acting -----------------------------------------------------------------------
    @property
    def architecture_id(self) -> str:
        """What two agents must share to average their weights. per_robot: not K."""
        return self.net.architecture_id

    def fits(self, obs_dim: int, dims: int) -> bool:
        """Whether this agent acts on observations of obs_dim values with `dims` action
        dimensions (robots): mlp only on its own, per_robot on any K."""
        return self.net.fits(obs_dim, dims)

    def full_mask(self, n: int, dims: int | None = None) -> np.ndarray:
        """Everything allowed, (n, dims, width); dims: per_robot's K (default len(nvec))."""
        return self.net.full_mask(n, len(self.nvec) if dims is None else dims)

    def _obs(self, obs: np.ndarray, learn: bool) -> torch.Tensor:
        obs = np.asarray(obs, np.float32)
        self.net.check_observation(obs.shape)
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
        dims = self.net.dims(x.shape[1])
        m = torch.as_tensor(np.asarray(self.full_mask(len(x), dims) if mask is None else mask,
                                       bool))
        want = (len(x), dims, self.net.width)
        if tuple(m.shape) != want:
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

    @torch.no_grad()
    def log_probs(self, obs: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Masked log-probabilities (N, dims, width) of the policy, without learning."""
        x = self._obs(obs, learn=False)
        return self.net.dist(x, torch.as_tensor(np.asarray(mask, bool))).numpy()

    def record(self, reward: np.ndarray, terminated: np.ndarray, truncated: np.ndarray,
               final_obs: np.ndarray | None = None) -> None:
        """The outcome of the last act(), kept for update(): the raw reward, the running
        std of the discounted return and, at a truncation (time limit) with final_obs
        given, the value of the final observation."""
        if self._pending is None:
            raise RuntimeError("record() needs an act(..., learn=True) before it")
        x, m, action, logp, value = self._pending
        self._pending = None
        truncated = np.asarray(truncated, bool) & ~np.asarray(terminated, bool)
        ended = np.asarray(terminated, bool) | truncated
        reward = np.array(reward, np.float64)   # a copy: the caller may reuse its array
        return_std = self.track_return(reward, ended)
        # V(final obs) now, while the observation statistics are this step's
        time_limit = torch.as_tensor(truncated if final_obs is not None
                                     else np.zeros(len(reward), bool))
        final_value = torch.zeros(len(reward))
        if time_limit.any():
            with torch.no_grad():
                fin = self._obs(np.asarray(final_obs)[truncated], learn=False)
                final_value[time_limit] = self.net.value(fin).squeeze(-1)
        done = torch.as_tensor(ended, dtype=torch.float32)
        r = self.rollout
        for lst, v in ((r.obs, x), (r.mask, m), (r.action, action), (r.logp, logp),
                       (r.value, value), (r.reward, reward), (r.return_std, return_std),
                       (r.final_value, final_value), (r.time_limit, time_limit),
                       (r.done, done)):
            lst.append(v)
        self.steps += len(reward)

    def track_return(self, reward: np.ndarray, ended: np.ndarray) -> float | np.ndarray:
        """With norm_reward: the running discounted return and its statistics moved on by
        one step; the std that this step's rewards are divided by (1.0 without)."""
        if not self.config.norm_reward:
            return 1.0
        if self.returns is None:
            self.returns = np.zeros(len(reward))
        self.returns = self.returns * self.config.gamma + reward
        self.return_rms.update(self.returns)
        self.returns[ended] = 0.0
        return np.sqrt(self.return_rms.var + 1e-8)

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
        logp, value, done = torch.stack(r.logp), torch.stack(r.value), torch.stack(r.done)
        # reward scaling (norm_reward): each step's rewards over the running std of the
        # discounted return at that step
        reward = np.stack(r.reward) / np.asarray(r.return_std)[:, None]
        reward = torch.as_tensor(reward.astype(np.float32))
        # time-limit bootstrap: a truncated episode would have gone on, worth gamma V(final)
        reward = torch.where(torch.stack(r.time_limit),
                             reward + c.gamma * torch.stack(r.final_value), reward)
        # GAE (Alg. 1 line 6)
        with torch.no_grad():
            next_value = self.net.value(self._obs(next_obs, learn=False)).squeeze(-1)
            adv = gae(reward, value, done, next_value, c.gamma, c.gae_lambda)
            ret = adv + value
        # flatten the (steps, N) batch
        b_obs, b_mask = obs.flatten(0, 1), mask.flatten(0, 1)
        b_action, b_logp = action.flatten(0, 1), logp.flatten(0, 1)
        b_adv, b_ret, b_value = adv.flatten(), ret.flatten(), value.flatten()
        size = len(b_adv)
        stats = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "approx_kl": 0.0,
                 "clip_frac": 0.0}
        n_mb = 0
        mb_size = c.samples_per_minibatch(size)
        for _ in range(c.update_epochs):
            order = self.shuffle_rng.permutation(size)
            for start in range(0, size, mb_size):
                mb = torch.as_tensor(order[start:start + mb_size])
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
        self.rollout = RolloutBuffer()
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
            "shuffle_rng": rng_state(self.shuffle_rng),
            "updates": self.updates, "steps": self.steps, "total_updates": self.total_updates,
            "rollout": asdict(self.rollout),
        }

    def policy_state(self) -> dict:
        """What acting (and learning on from it) needs: state_dict() without the optimizer's
        moments and the rollout under way, a third of the size. A model to deploy."""
        d = self.state_dict()
        del d["optimizer"], d["rollout"]
        return d

    def load_state_dict(self, d: dict) -> None:
        if d.get("architecture_id") != self.architecture_id:
            raise ValueError(f"checkpoint architecture {d.get('architecture_id')!r} does not "
                             f"match this agent's {self.architecture_id!r}")
        self.net.load_state_dict(d["net"])
        if "optimizer" in d:   # a deployed model (policy_state) has no moments
            self.optimizer.load_state_dict(d["optimizer"])
        self.obs_rms.load_state_dict(d["obs_rms"])
        self.return_rms.load_state_dict(d["return_rms"])
        self.returns = None if d["returns"] is None else np.array(d["returns"])
        self.sample_gen.set_state(d["sample_gen"])
        set_rng_state(self.shuffle_rng, d["shuffle_rng"])
        self.updates, self.steps = d["updates"], d["steps"]
        self.total_updates = d["total_updates"]
        self.rollout = RolloutBuffer(**d.get("rollout", {}))

    @classmethod
    def from_state_dict(cls, d: dict) -> PPO:
        agent = cls(d["obs_dim"], d["nvec"], PPOConfig(**d["config"]))
        agent.load_state_dict(d)
        return agent

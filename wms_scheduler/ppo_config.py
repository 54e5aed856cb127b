"""PPOConfig: the PPO agent's hyperparameters, apart from the agent (wms_scheduler.ppo), so
that reading its fields (the WMS node's `ppo.*` parameters) loads no torch: a heuristic WMS
declares them without ever building an agent. Constructing one checks the network's name
against wms_scheduler.networks.NETWORKS, which does load torch.
"""

from __future__ import annotations

from dataclasses import dataclass

from .observation import PER_ROBOT_FEATURES


@dataclass
class PPOConfig:
    """Hyperparameters. Table I of the paper where it gives one; the rest are CleanRL's
    and stable-baselines3's usual defaults."""

    learning_rate: float = 1e-4
    """Adam step size (Table I)"""
    minibatch_size: int = 20
    """samples per gradient step (Table I, "batch size"); used when num_minibatches is 0"""
    num_minibatches: int = 0
    """0: minibatches of minibatch_size (the paper's setting). n > 0: each epoch splits the
    rollout into n minibatches, as CleanRL and stable-baselines3 size them: the update is
    then bound by arithmetic, not by the per-step overhead of 20-sample steps"""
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
        from .networks import NETWORKS  # torch: only where an agent is configured

        if self.network not in NETWORKS:
            raise ValueError(f"ppo.network: {self.network!r}: expected one of "
                             f"{', '.join(NETWORKS)}")
        checks = {"learning_rate": self.learning_rate > 0,
                  "minibatch_size": self.minibatch_size >= 1,
                  "num_minibatches": self.num_minibatches >= 0,
                  "gamma": 0 < self.gamma <= 1, "clip_coef": self.clip_coef > 0,
                  "rollout_steps": self.rollout_steps >= 1,
                  "update_epochs": self.update_epochs >= 1,
                  "gae_lambda": 0 <= self.gae_lambda <= 1, "hidden": len(self.hidden) >= 1,
                  "robot_features": self.robot_features >= 1}
        for key, ok in checks.items():
            if not ok:
                raise ValueError(f"ppo.{key}: {getattr(self, key)!r}: out of range")

    # Derived values: they depend on the number N of parallel environments ------------
    def batch_size(self, n_envs: int) -> int:
        """Samples per update: rollout_steps * N."""
        return self.rollout_steps * n_envs

    def samples_per_minibatch(self, batch: int) -> int:
        """Samples per gradient step for a rollout of `batch` samples."""
        n = self.num_minibatches
        return self.minibatch_size if n == 0 else max(1, -(-batch // n))

    def minibatches_per_epoch(self, n_envs: int) -> int:
        """Gradient steps per pass over a rollout; the last minibatch holds the remainder
        (a minibatch of 1 sample skips advantage normalisation)."""
        batch = self.batch_size(n_envs)
        return -(-batch // self.samples_per_minibatch(batch))

    def optimizer_steps_per_update(self, n_envs: int) -> int:
        """Adam steps per update. The defaults with 8 environments: 2048 samples, 103
        minibatches x 4 epochs = 412; the WMS node (N = 1): 13 x 4 = 52."""
        return self.update_epochs * self.minibatches_per_epoch(n_envs)

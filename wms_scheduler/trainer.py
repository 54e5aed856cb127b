"""In-process training: one PPO agent per warehouse on the batched engine.

"DL" (the paper's baseline): every warehouse trains its own agent on its own experience.
Each warehouse gets `envs` parallel copies of itself, stepped together by one engine, and
the policy forward is batched over them. The warehouses run on (env.py: continuing); an
episode is a window of episode_slots slots. A checkpoint (after an update) holds the agent
and the whole environment state, so a resumed run continues exactly as if never stopped.

Checkpoints are files of wms_scheduler.checkpoint: arrays plus JSON, written atomically,
read without unpickling anything (a checkpoint path can be a node parameter, set by
anyone on the ROS domain). They hold "agent" (PPO.state_dict()), "observation", "config"
(the warehouse trained on, as its ROS parameters) and, from a WarehouseLearner, the state
of its environments and episode log ("env" ...).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from sim_warehouse.config import Layout, WarehouseConfig
from sim_warehouse.view import SlotView

from . import checkpoint
from .acting import DEFAULT_ACTING, check_acting, work_conserving
from .env import WarehouseVecEnv
from .observation import encode
from .policies import Policy
from .ppo import PPO, PPOConfig
from .reward import RewardConfig

#: evaluation seeds start here; training seeds stay far below it
EVAL_SEED_BASE = 1_000_000


#: training seeds (--seed) stay below this, so train_seed stays below EVAL_SEED_BASE
MAX_TRAIN_SEED = 999


def train_seed(seed: int, warehouse_id: int) -> int:
    if not 0 <= seed <= MAX_TRAIN_SEED:
        raise ValueError(f"seed: {seed}: training seeds run from 0 to {MAX_TRAIN_SEED}, "
                         "so they never meet the evaluation seeds")
    return seed * 1000 + warehouse_id


@dataclass(frozen=True)
class Profile:
    """How a warehouse's learner is sized: parallel copies of the warehouse, the PPO batch
    they fill, and the network (the rest of PPOConfig is the same for every profile)."""

    envs: int
    rollout_steps: int
    num_minibatches: int
    learning_rate: float
    network: str = "mlp"
    hidden: tuple[int, ...] = PPOConfig.hidden
    update_epochs: int = PPOConfig.update_epochs

    def ppo(self, **overrides) -> PPOConfig:
        return PPOConfig(**{"rollout_steps": self.rollout_steps,
                            "num_minibatches": self.num_minibatches,
                            "learning_rate": self.learning_rate, "network": self.network,
                            "hidden": self.hidden, "update_epochs": self.update_epochs,
                            **overrides})


#: "paper": Table I's minibatches of 20 samples at lr 1e-4, bound by per-step overhead
#: (about 1,000 env-steps/s); "fast": many copies of the warehouse and an update of 16
#: minibatches per epoch (about 1,000 samples each), bound by arithmetic.
#: `./wms bench --only ppo` measures both and compares what they learn.
#: "per_robot": the fast profile's batch for the per-robot network, two layers of 64 and
#: two epochs (its layers run once per robot: at Table I's width it does about 6x the
#: MLP's arithmetic; two epochs learned as four did at equal env steps, in 3/4 the time).
PROFILES = {"paper": Profile(envs=8, rollout_steps=256, num_minibatches=0, learning_rate=1e-4),
            "fast": Profile(envs=256, rollout_steps=64, num_minibatches=16, learning_rate=3e-4),
            "per_robot": Profile(envs=256, rollout_steps=64, num_minibatches=16,
                                 learning_rate=3e-4, network="per_robot", hidden=(64, 64),
                                 update_epochs=2)}


@dataclass
class EpisodeLog:
    episode: int
    reward: float        # total reward of the episode
    mean_queue: float    # mean tasks waiting after each decision
    steps: int           # agent steps so far (all parallel copies)


@dataclass
class WarehouseLearner:
    """A warehouse's agent, its environments and its episode bookkeeping."""

    config: WarehouseConfig
    agent: PPO
    env: WarehouseVecEnv
    obs: np.ndarray | None = None
    mask: np.ndarray | None = None
    episodes: int = 0
    log: list[EpisodeLog] = field(default_factory=list)
    _reward_sum: np.ndarray | None = None
    _queue_sum: np.ndarray | None = None

    @classmethod
    def create(cls, cfg: WarehouseConfig, envs: int, seed: int, ppo: PPOConfig,
               observation: str = "paper", reward_cfg: RewardConfig | None = None):
        env = WarehouseVecEnv([cfg] * envs, train_seed(seed, cfg.warehouse_id), observation,
                              reward_cfg)
        agent = PPO(env.obs_dim, env.nvec, ppo)
        learner = cls(cfg, agent, env)
        learner.obs, learner.mask = env.reset()
        learner._reward_sum = np.zeros(envs)
        learner._queue_sum = np.zeros(envs)
        return learner

    def rollout_and_update(self) -> dict:
        """Collect one rollout (rollout_steps per copy) and update the agent."""
        assert self.obs is not None and self._reward_sum is not None \
            and self._queue_sum is not None, "a learner from create() or load()"
        while not self.agent.ready:
            action = self.agent.act(self.obs, self.mask)
            self.obs, self.mask, r, term, trunc, info = self.env.step(action)
            self.agent.record(r, term, trunc, info.get("final_obs"))
            self.log_step(r, info)
        return self.agent.update(self.obs)

    def log_step(self, r: np.ndarray, info: dict) -> None:
        """A step's rewards and queues into the episode log (after the agent counted it)."""
        assert self._reward_sum is not None and self._queue_sum is not None
        self._reward_sum += r
        self._queue_sum += info["queue"]
        if info["episode_end"]:   # every copy's window ends in the same slot
            for i in range(self.env.num_envs):
                self.log.append(EpisodeLog(self.episodes, float(self._reward_sum[i]),
                                           float(self._queue_sum[i] / self.env.episode_slots),
                                           self.agent.steps))
                self.episodes += 1
            self._reward_sum[:] = self._queue_sum[:] = 0.0

    # Checkpoints ------------------------------------------------------------------
    def save(self, path: Path) -> None:
        """The agent, the environments (its `envs` copies of its warehouse) and the
        episode bookkeeping: load() goes on exactly from here."""
        log = {k: np.array([getattr(e, k) for e in self.log], t)
               for k, t in (("episode", np.int64), ("reward", np.float64),
                            ("mean_queue", np.float64), ("steps", np.int64))}
        state = {"agent": self.agent.state_dict(), "observation": self.env.observation,
                 "config": self.config, "env": self.env.state_dict(),
                 "envs": self.env.num_envs, "reward_cfg": asdict(self.env.reward_cfg),
                 "obs": self.obs, "mask": self.mask, "episodes": self.episodes, "log": log,
                 "reward_sum": self._reward_sum, "queue_sum": self._queue_sum}
        save_checkpoint(path, state)

    @classmethod
    def load(cls, path: Path) -> WarehouseLearner:
        """A learner from save(); ValueError of one line when the file cannot be used."""
        state = load_checkpoint(path)
        if "env" not in state:
            raise ValueError(f"checkpoint {str(path)!r}: a policy checkpoint without training "
                             "state")
        try:
            cfg = state["config"]
            env = WarehouseVecEnv([cfg] * state["envs"], 0, state["observation"],
                                  RewardConfig(**state["reward_cfg"]))
            env.load_state_dict(state["env"])   # the seed above is replaced by the saved state
            learner = cls(cfg, PPO.from_state_dict(state["agent"]), env)
            learner.obs, learner.mask = state["obs"], state["mask"]
            learner.episodes = state["episodes"]
            log = state["log"]
            learner.log = [EpisodeLog(int(e), float(r), float(q), int(s)) for e, r, q, s in
                           zip(log["episode"], log["reward"], log["mean_queue"], log["steps"])]
            learner._reward_sum, learner._queue_sum = state["reward_sum"], state["queue_sum"]
        except _DAMAGED as e:
            raise _damaged(path, "training state", e) from None
        return learner


def learners_for(configs: list[WarehouseConfig], envs: int, seed: int, ppo: PPOConfig,
                 observation: str = "paper", reward_cfg: RewardConfig | None = None
                 ) -> list[WarehouseLearner]:
    """One learner per warehouse of a run: each agent seeded with its warehouse's
    train_seed, so the warehouses draw their own actions and minibatch orders (one seed
    for all made the three agents' random streams identical)."""
    return [WarehouseLearner.create(c, envs, seed,
                                    replace(ppo, seed=train_seed(seed, c.warehouse_id)),
                                    observation, reward_cfg) for c in configs]


#: a warehouse's file in a run directory of ./wms train (and of the demo, the reproduction)
CHECKPOINT_FILE = "checkpoint.pt"


def checkpoint_path(out: str | Path, warehouse: WarehouseConfig | str) -> Path:
    """Where a run directory holds a warehouse's checkpoint: <out>/<name>/checkpoint.pt,
    name the warehouse's (WarehouseConfig.name, "warehouse_<m>")."""
    name = warehouse.name if isinstance(warehouse, WarehouseConfig) else warehouse
    return Path(out) / name / CHECKPOINT_FILE


def save_checkpoint(path: Path, state: dict) -> None:
    """Write a checkpoint atomically (a crash mid-save keeps the old file); its "config",
    a WarehouseConfig, is kept as the config's ROS parameters."""
    state = dict(state)
    if isinstance(state.get("config"), WarehouseConfig):
        state["config"] = state["config"].to_params()
    checkpoint.save(path, state)


def load_checkpoint(path: str | Path) -> dict:
    """Read a checkpoint file; ValueError with the reason if it is missing or not one.
    Nothing in it is unpickled: a crafted file runs no code."""
    try:
        state = checkpoint.load(path)
    except ValueError as e:
        raise ValueError(f"checkpoint {e}") from None
    if "agent" not in state:
        raise ValueError(f"checkpoint {str(path)!r}: not a fed_wms checkpoint (no agent)")
    if "config" in state:
        try:
            if not isinstance(state["config"], dict):
                raise TypeError(f"{type(state['config']).__name__}, not a dict of parameters")
            state["config"] = WarehouseConfig.from_params(state["config"])
        except _DAMAGED as e:
            raise _damaged(path, "config", e) from None
    return state


#: what a state of the wrong structure raises on the way into the agent or environment
_DAMAGED = (KeyError, TypeError, ValueError, AttributeError, IndexError, RuntimeError)


def _damaged(path: str | Path, what: str, e: Exception) -> ValueError:
    reason = " ".join(str(e).split())[:200]
    return ValueError(f"checkpoint {str(path)!r}: damaged {what} ({type(e).__name__}: {reason})")


def load_agent(path: str | Path) -> tuple[PPO, dict]:
    """The agent of a checkpoint, and the rest of the checkpoint (config, observation)."""
    state = load_checkpoint(path)
    try:
        return PPO.from_state_dict(state["agent"]), state
    except _DAMAGED as e:
        raise _damaged(path, "agent state", e) from None


def agent_policy(agent: PPO, observation: str, layout: Layout,
                 acting: str = DEFAULT_ACTING) -> Policy:
    """A trained agent as a heuristic-shaped Policy (view, mask) -> actions, for the runner,
    the evaluation and the node; it acts without learning (the normaliser stays fixed).
    acting: wms_scheduler.acting's rule (deployed, most_probable or sample)."""
    check_acting(acting)

    def act(view: SlotView, mask: np.ndarray) -> np.ndarray:
        obs = encode(observation, view, layout)
        if acting == "deployed":
            logp = agent.log_probs(obs, mask)
            return work_conserving(logp, logp.argmax(-1), view.queue_len, view.robots.free)
        return agent.act(obs, mask, learn=False,
                         deterministic=acting == "most_probable").astype(np.int8)

    return act


class OnlineLearner:
    """PPO learning from a stream of decisions, one warehouse: the WMS node in learn mode.

    Called like a Policy for every slot; `reward()` closes the slot's step. The calls
    reach the agent in the order WarehouseLearner makes them (act, record, update when
    the rollout is full, act), so a lockstep ROS run and an in-process run with one
    parallel warehouse and the same seeds give the same weights.
    """

    def __init__(self, agent: PPO, observation: str, layout: Layout,
                 on_update: Callable[[dict], None] | None = None):
        self.agent, self.observation, self.layout = agent, observation, layout
        self.on_update = on_update   # gets each update's statistics, before the next act
        self._reward: float | None = None

    def __call__(self, view: SlotView, mask: np.ndarray) -> np.ndarray:
        obs = encode(self.observation, view, self.layout)
        if self._reward is not None:
            self.agent.record(np.array([self._reward]), np.zeros(1, bool), np.zeros(1, bool))
            self._reward = None
            if self.agent.ready:
                stats = self.agent.update(obs)
                if self.on_update is not None:   # a checkpoint here resumes exactly
                    self.on_update(stats)
        return self.agent.act(obs, mask).astype(np.int8)

    def reward(self, r: float) -> None:
        self._reward = float(r)

    def state_dict(self) -> dict:
        return {"agent": self.agent.state_dict(), "observation": self.observation}

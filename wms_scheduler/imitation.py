"""A warm start for PPO: the policy imitates a heuristic before it learns (behaviour cloning
with DAgger's relabelling, Ross et al. 2011), so learning starts at the heuristic's level.

One iteration (imitate_epoch) on a WarehouseLearner:
1. roll its environments on for `steps` slots; each slot, every copy runs the teacher
   (probability beta_i = beta ** i, i the iteration) or the student acting as deployed
   (wms_scheduler.acting), and every visited state is labelled with the teacher's action:
   states the student reaches by itself get the teacher's answer (DAgger), not only the
   states the teacher reaches;
2. keep the labelled states (the aggregate of all iterations, at most `keep` samples: the
   oldest go first) with the discounted returns of what was run (GAE targets of the
   agent's own gamma and lambda, rewards scaled as PPO scales them, so the value head
   starts where PPO needs it);
3. take `minibatches` Adam steps (the agent's own optimizer) on the masked cross-entropy
   of the teacher's actions over the robots that can act (a busy robot, or one without a
   task to take, has only "idle"), plus vf_coef times the value regression.
The steps count as training steps, and the episodes they cover go into the learner's log,
so the warm start's budget is part of the run's.

In FL every warehouse imitates its own teacher on its own states and the server averages
the weights as after any local epoch (wms_scheduler.federated: an imitation epoch is a
local epoch), so nothing but weights leaves a site.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .acting import work_conserving
from .policies import HEURISTICS, Policy, make_policy
from .ppo import gae
from .runner import run_policy
from .trainer import WarehouseLearner, agent_policy


@dataclass(frozen=True)
class ImitationConfig:
    teacher: str = "nearest"
    """the heuristic to imitate (wms_scheduler.policies.HEURISTICS)"""
    iterations: int = 12
    """DAgger iterations (imitation epochs) before PPO starts"""
    steps: int = 32
    """slots per copy of the warehouse per iteration"""
    beta: float = 0.5
    """iteration i runs the teacher with probability beta ** i (iteration 0: the teacher)"""
    minibatches: int = 32
    """Adam steps per iteration"""
    minibatch_size: int = 1024
    keep: int = 200_000
    """labelled samples kept from all iterations"""
    vf_coef: float = 0.5
    """weight of the value regression"""

    def __post_init__(self):
        if self.teacher not in HEURISTICS:
            raise ValueError(f"warm-start: {self.teacher!r}: not a heuristic (known: "
                             f"{', '.join(HEURISTICS)})")
        checks = {"iterations": self.iterations >= 0, "steps": self.steps >= 1,
                  "beta": 0 <= self.beta <= 1, "minibatches": self.minibatches >= 1,
                  "minibatch_size": self.minibatch_size >= 1, "keep": self.keep >= 1,
                  "vf_coef": self.vf_coef >= 0}
        for key, ok in checks.items():
            if not ok:
                raise ValueError(f"imitation.{key}: {getattr(self, key)!r}: out of range")


class Imitation:
    """The warm start of one learner: its teacher, its aggregated data, its iteration."""

    def __init__(self, learner: WarehouseLearner, config: ImitationConfig, seed: int):
        self.learner, self.config = learner, config
        self.teacher: Policy = make_policy(config.teacher, learner.config.layout, seed)
        self.rng = np.random.default_rng(seed)
        self.iteration = 0
        self.data: dict[str, torch.Tensor] = {}

    @property
    def done(self) -> bool:
        return self.iteration >= self.config.iterations

    def epoch(self) -> dict:
        """One DAgger iteration: collect, label, fit. Returns its statistics."""
        fresh = self._collect()
        for key, value in fresh.items():
            old = self.data.get(key)
            joined = value if old is None else torch.cat([old, value])
            self.data[key] = joined[-self.config.keep:]
        stats = self._fit()
        stats["beta"] = self.config.beta ** self.iteration
        self.iteration += 1
        return stats

    def _collect(self) -> dict[str, torch.Tensor]:
        ln, agent, c = self.learner, self.learner.agent, self.config
        assert ln.obs is not None and ln.mask is not None, "a learner from create() or load()"
        beta = c.beta ** self.iteration
        xs, masks, labels, rewards, values = [], [], [], [], []
        for _ in range(c.steps):
            view = ln.env.view
            teacher = self.teacher(view, ln.mask)
            x = agent._obs(ln.obs, learn=True)       # the statistics follow the states seen
            m = torch.as_tensor(ln.mask)
            with torch.no_grad():
                logp = agent.net.dist(x, m).numpy()
                values.append(agent.net.value(x).squeeze(-1))
            student = work_conserving(logp, logp.argmax(-1), view.queue_len, view.robots.free)
            run = np.where((self.rng.random(len(teacher)) < beta)[:, None], teacher, student)
            ln.obs, ln.mask, r, _, _, info = ln.env.step(run)
            std = agent.track_return(r, np.zeros(len(r), bool))
            agent.steps += len(r)
            ln.log_step(r, info)
            xs.append(x)
            masks.append(m)
            labels.append(torch.as_tensor(teacher.astype(np.int64)))
            rewards.append(torch.as_tensor((r / std).astype(np.float32)))
        with torch.no_grad():
            next_value = agent.net.value(agent._obs(ln.obs, learn=False)).squeeze(-1)
        value = torch.stack(values)
        reward = torch.stack(rewards)
        adv = gae(reward, value, torch.zeros_like(reward), next_value, agent.config.gamma,
                  agent.config.gae_lambda)
        return {"obs": torch.cat(xs), "mask": torch.cat(masks), "label": torch.cat(labels),
                "ret": (adv + value).flatten()}

    def _fit(self) -> dict:
        agent, c, d = self.learner.agent, self.config, self.data
        size = len(d["label"])
        totals = {"imitation_loss": 0.0, "value_loss": 0.0, "agreement": 0.0}
        for _ in range(c.minibatches):
            mb = torch.as_tensor(self.rng.integers(0, size, min(c.minibatch_size, size)))
            obs, mask, label = d["obs"][mb], d["mask"][mb], d["label"][mb]
            logp = agent.net.dist(obs, mask)
            # robots with a choice: more than "idle" allowed
            acts = mask.sum(-1) > 1
            nll = -logp.gather(-1, label.unsqueeze(-1)).squeeze(-1)
            ce = (nll * acts).sum() / acts.sum().clamp(min=1)
            v_loss = 0.5 * ((agent.net.value(obs).squeeze(-1) - d["ret"][mb]) ** 2).mean()
            loss = ce + c.vf_coef * v_loss
            agent.optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(agent.net.parameters(), agent.config.max_grad_norm)
            agent.optimizer.step()
            with torch.no_grad():
                same = (logp.argmax(-1) == label) | ~acts
                totals["agreement"] += same.all(-1).float().mean().item()
            totals["imitation_loss"] += ce.item()
            totals["value_loss"] += v_loss.item()
        return {k: v / c.minibatches for k, v in totals.items()}


def agreement(learner: WarehouseLearner, teacher: str, slots: int, seed: int) -> dict:
    """How often the learner's deployed action equals the teacher's on states of its own
    (deployed) run, over the decisions (robots that can act):

      decision_agreement  robot by robot
      type_agreement      robots of one type (speed) taken together: the kinds given to
                          each type's free robots, as counts. A heuristic that gives one
                          task to the first of several free robots of a type picks it by
                          its place in the fleet list, which a per-robot model cannot see
                          (its weights are shared over robots: no index); which of them
                          takes it is then a tie for the teacher, not a decision
      slot_agreement      every robot of the slot
    """
    cfg = learner.config
    student = agent_policy(learner.agent, learner.env.observation, cfg.layout)
    teach = make_policy(teacher, cfg.layout, seed)
    counts = {"decisions": 0, "agree": 0, "type_agree": 0, "slots": 0, "slots_agree": 0}

    def compare(view, mask):
        mine, theirs = student(view, mask), teach(view, mask)
        acts = mask.sum(-1) > 1
        counts["decisions"] += int(acts.sum())
        counts["agree"] += int(((mine == theirs) & acts).sum())
        counts["slots"] += len(mine)
        counts["slots_agree"] += int(((mine == theirs) | ~acts).all(-1).sum())
        speed = view.robots.speed_mps
        for v in np.unique(speed):
            group = acts & (speed == v)
            for kind in range(3):   # matched counts of each action within the type
                counts["type_agree"] += int(np.minimum(((mine == kind) & group).sum(1),
                                                       ((theirs == kind) & group).sum(1)).sum())
        return mine

    run_policy([cfg] * 16, compare, slots, seed)
    n = max(counts["decisions"], 1)
    return {"decision_agreement": counts["agree"] / n, "type_agreement": counts["type_agree"] / n,
            "slot_agreement": counts["slots_agree"] / max(counts["slots"], 1),
            "decisions": counts["decisions"]}

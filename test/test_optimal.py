"""The exact optimum of a small warehouse (wms_scheduler.optimal): RVI against independent
solutions, the chain against the engine, the heuristics and PPO against the optimum.

Independent checks: every deterministic policy of a tiny MDP, evaluated with a kernel
built here by enumeration; policy iteration (exact linear solves) on the small preset; the
engine's own one-slot moves (chi-square against the kernel's rows); a long simulation of a
heuristic's own code against its exact value on the chain.
"""

from __future__ import annotations

import itertools
import json
import math
import time

import numpy as np
import pytest
import torch
from scipy import stats

from sim_warehouse.config import load_preset
from sim_warehouse.engine import BatchEngine
from sim_warehouse.stats import mean_ci
from sim_warehouse.view import action_mask
from wms_scheduler import optimal as opt
from wms_scheduler.policies import HEURISTICS, make_policy
from wms_scheduler.ppo import PPOConfig
from wms_scheduler.reward import RewardConfig
from wms_scheduler.runner import run_policy
from wms_scheduler.trainer import EVAL_SEED_BASE, WarehouseLearner, agent_policy
from wms_tools.cli import optimal as cmd_optimal

Z = 4.0  # two-sided; P(|N(0,1)| > 4) = 6e-5: a seeded pass is no luck of the draw
Z_CONFIDENCE = 1 - 2 * stats.norm.sf(Z)


@pytest.fixture(scope="module")
def small():
    (cfg,) = load_preset("small")
    mdp = opt.SlotMDP.from_config(cfg)
    sol = opt.solve(mdp)
    return cfg, mdp, sol, opt.evaluate(mdp, sol.start)


def _mask(flags: np.ndarray) -> np.ndarray:
    """(N, K) bool -> (N,) bit masks, bit k = robot k."""
    return (flags.astype(np.int64) << np.arange(flags.shape[1])).sum(1)


# RVI against independent solutions ------------------------------------------------
def _enumerated_kernel(p, lam, q_max, drop_cost):
    """For every (state, start mask): the next-state law and the cost, by plain enumeration
    of completions and arrivals (nothing shared with optimal.py but the state numbering and
    the drop charge's weight)."""
    k = len(p)
    n_masks = 1 << k
    arrivals = [stats.poisson.pmf(j, lam) for j in range(200)]
    law, cost = {}, {}
    for q, busy, start in itertools.product(range(q_max + 1), range(n_masks), range(n_masks)):
        if start & busy or bin(start).count("1") > q:
            continue
        q_post, b_post = q - bin(start).count("1"), busy | start
        row = np.zeros((q_max + 1) * n_masks)
        for done in range(n_masks):
            if done & ~b_post:
                continue
            pr = math.prod(p[r] if done >> r & 1 else (1 - p[r] if b_post >> r & 1 else 1)
                           for r in range(k))
            for j, pj in enumerate(arrivals):
                row[min(q_post + j, q_max) * n_masks + (b_post & ~done)] += pr * pj
        drops = sum(pj * max(q_post + j - q_max, 0) for j, pj in enumerate(arrivals))
        law[q * n_masks + busy, start] = row
        cost[q * n_masks + busy, start] = (q_post + drop_cost * drops, q_post)
    return law, cost


def _gain(law, cost, policy):
    """Long-run mean cost and mean queue of a deterministic policy {state: start mask}."""
    n = len(policy)
    p = np.array([law[s, policy[s]] for s in range(n)])
    a = p.T - np.eye(n)
    a[-1] = 1.0
    pi = np.linalg.solve(a, np.eye(n)[-1])
    return (float(sum(pi[s] * cost[s, policy[s]][0] for s in range(n))),
            float(sum(pi[s] * cost[s, policy[s]][1] for s in range(n))))


def test_rvi_finds_the_best_of_every_deterministic_policy():
    # two robots, a fast and a 4x slower one, Q cut at 3: 16 states, 3072 policies
    mdp = opt.SlotMDP([0.6, 0.15], 0.4, q_max=3)
    law, cost = _enumerated_kernel(mdp.p_done, mdp.arrival_mean, mdp.q_max, mdp.drop_cost)
    choices = [[a for a in range(mdp.n_masks) if (s, a) in law] for s in range(mdp.n_states)]
    gains = [_gain(law, cost, dict(enumerate(pol))) for pol in itertools.product(*choices)]
    assert len(gains) == 3072
    best = min(g for g, _ in gains)
    sol = opt.solve(mdp, tol=1e-12)
    assert sol.converged
    assert abs(sol.gain - best) <= sol.gain_error + 1e-10
    g, q = _gain(law, cost, dict(enumerate(sol.start.tolist())))
    assert g == pytest.approx(best, abs=1e-10)
    # evaluate() agrees with the enumerated chain on the solved policy and on another one
    assert opt.evaluate(mdp, sol.start).mean_queue == pytest.approx(q, abs=1e-12)
    other = opt.slowest_free(mdp)
    assert opt.evaluate(mdp, other).mean_queue == pytest.approx(
        _gain(law, cost, dict(enumerate(other.tolist())))[1], abs=1e-12)
    # window_mean: a run's expected window from empty, pushed through the enumerated chain
    p = np.array([law[s, int(a)] for s, a in enumerate(sol.start)])
    q_after = np.array([cost[s, int(a)][1] for s, a in enumerate(sol.start)])
    laws = [np.eye(mdp.n_states)[0]]
    for _ in range(19):
        laws.append(laws[-1] @ p)
    assert opt.window_mean(mdp, sol.start, 5, 20) == pytest.approx(
        np.mean([d @ q_after for d in laws[5:]]), abs=1e-12)
    # the bracket is not vacuous: the second best policy lies outside it
    assert sorted({round(g, 12) for g, _ in gains})[1] > sol.gain + sol.gain_error


def test_rvi_equals_policy_iteration_on_the_small_preset(small):
    # Howard's policy iteration: solve g + h = c + P h (h(0) = 0) for the current policy
    # exactly, switch every state to a strictly better start mask, until none is: a
    # different algorithm that ends exactly at an optimal policy
    _, mdp, sol, _ = small
    kernel = mdp.kernel()
    cost = mdp.q_of + mdp.drop_cost * mdp.dropped[mdp.q_of]       # of a post-decision state
    feasible = mdp.post >= 0
    post_all = np.where(feasible, mdp.post, 0)
    n = mdp.n_states
    policy = opt.fastest_free(mdp)
    rounds = 0
    while rounds < 50:
        rounds += 1
        post = mdp.post[np.arange(n), policy]
        a = np.eye(n) - kernel[post]
        a[:, 0] = 1.0                          # unknowns (g, h(1..)): column 0 carries g
        x = np.linalg.solve(a, cost[post])
        g, h = x[0], np.r_[0.0, x[1:]]
        value = np.where(feasible, (cost + kernel @ h)[post_all], np.inf)
        current = value[np.arange(n), policy]
        better = value.min(1) < current - 1e-9 * (1 + np.abs(current))
        if not better.any():
            break
        policy = np.where(better, value.argmin(1), policy)
    assert not better.any()    # it ended: no state can improve
    assert rounds > 1          # it started away from the optimum (fastest free is not optimal)
    assert abs(g - sol.gain) <= sol.gain_error + 1e-9
    assert opt.evaluate(mdp, policy).mean_queue == pytest.approx(
        opt.evaluate(mdp, sol.start).mean_queue, abs=1e-9)


# The chain against the engine -------------------------------------------------------
def _trace(cfg, mdp, policy, copies: int, slots: int, seed: int):
    """Every decision of a run on the engine from empty: the state before it, the robots it
    started, the state at the next decision and the requests refused; each (slots, copies)."""
    engine = BatchEngine([cfg] * copies, seed=seed)
    view = engine.view()

    def state():
        return mdp.index(np.minimum(view.queue_len.sum(1), mdp.q_max), _mask(~view.robots.free))

    out = []
    for _ in range(slots):
        before = state()
        step = engine.step(policy(view, action_mask(view)))
        view = engine.view()
        out.append((before, _mask(step.dispatch.kind != 0), state(), step.dispatch.refused))
    return tuple(np.array(x) for x in zip(*out))


@pytest.mark.slow
def test_the_engine_moves_as_the_kernel_says(small):
    # One chi-square over every (state, start mask) seen 2000 times or more in 820k engine
    # slots: next-state counts against the kernel's row. It tells robots 3% slower apart
    # (p ~ 1e-6 against 0.9 for the true kernel, measured on this run).
    cfg, mdp, sol, _ = small
    state, started, nxt, refused = _trace(cfg, mdp, opt.TablePolicy(mdp, sol.start), 1024, 800,
                                          seed=20240)
    assert refused.sum() == 0                    # the table asks only for what is granted
    assert (started == sol.start[state]).all()
    kernel = mdp.kernel()
    pairs = state.ravel() * mdp.n_masks + started.ravel()
    statistic, dof, tested = 0.0, 0, 0
    for pair in np.unique(pairs):
        to = nxt.ravel()[pairs == pair]
        if to.size < 2000:
            continue
        s, a = divmod(int(pair), mdp.n_masks)
        law = kernel[mdp.post[s, a]]
        observed = np.bincount(to, minlength=mdp.n_states)
        assert observed[law == 0].sum() == 0, mdp.describe_state(s)   # no impossible move
        big = law * to.size >= 5                 # chi-square bins; the other possible ones pooled
        e = np.r_[law[big], law[~big].sum()] * to.size
        o = np.r_[observed[big], observed[~big].sum()]
        keep = e > 0
        statistic += stats.chisquare(o[keep], e[keep] * o.sum() / e[keep].sum()).statistic
        dof += int(keep.sum()) - 1
        tested += 1
    assert tested >= 20, tested
    assert stats.chi2.sf(statistic, dof) > 1e-3, (statistic, dof)


@pytest.mark.slow
def test_a_heuristic_on_the_chain_matches_a_long_simulation_of_its_own_code(small):
    cfg, mdp, _, _ = small
    exact = opt.evaluate(mdp, opt.heuristic_start(mdp, "fcfs_fastest"))
    run, _ = run_policy([cfg] * 512, make_policy("fcfs_fastest", cfg.layout), slots=2300,
                        seed=7, warmup=300)
    slower = opt.SlotMDP(mdp.p_done * 0.9, mdp.arrival_mean, mdp.q_max)
    wrong = opt.evaluate(slower, opt.fastest_free(slower))   # negative control: robots 10% slower
    for name, precision in (("mean_queue", 0.15), ("utilization", 0.02)):
        mean, half = mean_ci(getattr(run, name), confidence=Z_CONFIDENCE)
        assert abs(mean - getattr(exact, name)) <= half, (name, mean, half, exact)
        assert half < precision * getattr(exact, name)
        assert abs(mean - getattr(wrong, name)) > half, (name, mean, half, wrong)


# Heuristics, the cut -----------------------------------------------------------------
def test_every_never_idle_heuristic_is_fastest_free_and_the_optimum_beats_it(small):
    # The small preset lists its fleet fastest first; the queues grant requests in fleet
    # order, so every never-idle heuristic starts the fastest free robots (which kind each
    # takes does not matter under exponential service).
    _, mdp, sol, best = small
    ff = opt.fastest_free(mdp)
    for name in HEURISTICS:
        if name == "random":
            with pytest.raises(opt.ModelError, match="not a policy of"):
                opt.heuristic_start(mdp, name)
            continue
        assert (opt.heuristic_start(mdp, name) == ff).all(), name
    ff_queue = opt.evaluate(mdp, ff).mean_queue
    slow_queue = opt.evaluate(mdp, opt.slowest_free(mdp)).mean_queue
    # the cobot is 10x slower than the AGV: the optimum leaves it idle at short queues
    assert best.mean_queue < ff_queue * (1 - 1e-3) < slow_queue
    assert best.idle_while_waiting > 0
    cobot = [t for t in opt.thresholds(mdp, sol.start) if t.robot == 2 and not t.busy]
    assert cobot[0].starts_from > 3 and all(t.monotone for t in opt.thresholds(mdp, sol.start))


def test_the_cut_is_negligible(small):
    cfg, mdp, _, best = small
    assert best.at_cut < 1e-9 and best.dropped_per_slot < 1e-10
    wider = opt.SlotMDP.from_config(cfg, q_max=2 * mdp.q_max)
    assert opt.evaluate(wider, opt.solve(wider).start).mean_queue == pytest.approx(
        best.mean_queue, rel=1e-8)


def test_bad_input_is_refused_with_a_reason():
    (cfg,) = load_preset("small")
    with pytest.raises(opt.ModelError, match="service_model"):
        opt.SlotMDP.from_config(cfg.replace(service_model="route"))
    with pytest.raises(opt.ModelError, match="q_max"):
        opt.SlotMDP.from_config(cfg, q_max=2)
    mdp = opt.SlotMDP.from_config(cfg, q_max=10)
    with pytest.raises(opt.ModelError, match="infeasible"):
        opt.evaluate(mdp, np.full(mdp.n_states, mdp.n_masks - 1))


# ./wms optimal -------------------------------------------------------------------------
@pytest.mark.slow
def test_the_command_reports_the_optimum_and_the_heuristics(small, capsys):
    _, mdp, _, best = small
    assert cmd_optimal.main(["--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["optimal"]["mean_queue"] == pytest.approx(best.mean_queue, rel=1e-12)
    assert out["optimal"]["converged"] and out["states"] == mdp.n_states
    by_name = {p["name"]: p for p in out["policies"]}
    assert set(by_name) == {*HEURISTICS, "slowest_free"}
    assert by_name["random"]["mean_queue"] is None
    assert out["best_heuristic"]["gap"] == pytest.approx(by_name["fcfs_fastest"]["gap"])
    assert out["best_heuristic"]["gap"] > 0
    assert cmd_optimal.main([]) == 0
    text = capsys.readouterr().out
    assert "optimal average queue" in text and "fcfs_fastest" in text


@pytest.mark.parametrize("argv, key", [
    (["--preset", "paper"], "service_model"),        # route service, 10 robots
    (["--q-max", "1"], "q_max"),
    (["--warehouse", "9"], "--warehouse"),
    (["--rates", "1,x"], "--rates"),
])
def test_the_command_refuses_bad_input_with_one_line(argv, key, capsys):
    assert cmd_optimal.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert key in err and "\n" not in err


# PPO against the optimum --------------------------------------------------------------
PPO_ENVS, PPO_UPDATES, PPO = opt.SMALL_PPO_ENVS, opt.SMALL_PPO_UPDATES, opt.SMALL_PPO
EVAL_COPIES, EVAL_SLOTS, EVAL_WARMUP = 1024, 1800, 300


@pytest.mark.slow
def test_ppo_comes_within_5_percent_of_the_optimal_average_queue(small):
    cfg, mdp, sol, best = small
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    learner = WarehouseLearner.create(cfg, PPO_ENVS, 0, PPOConfig(seed=0, **PPO), "paper",
                                      RewardConfig(kind="paper"))
    learner.agent.total_updates = PPO_UPDATES     # the horizon of the learning-rate annealing
    for _ in range(PPO_UPDATES):
        learner.rollout_and_update()
    trained_s = time.perf_counter() - t0
    policy = agent_policy(learner.agent, "paper", cfg.layout, "most_probable")
    # Evaluation on seeds disjoint from training (EVAL_SEED_BASE and up), from empty
    # warehouses. Control variate: a table policy `twin` doing what PPO did most often in
    # each state of a pilot run (its own seed; the optimum where the pilot never went) runs
    # the same copies with the same seed as PPO: both see the same arrivals and service
    # draws (the engine draws them whatever the decisions), so the paired differences vary
    # far less than PPO's own means. PPO's mean queue = the twin's exact value + the mean
    # difference, with a t interval over the independent copies.
    state, started, _, _ = _trace(cfg, mdp, policy, 256, 600, seed=EVAL_SEED_BASE + 1)
    votes = np.zeros((mdp.n_states, mdp.n_masks))
    np.add.at(votes, (state.ravel(), started.ravel()), 1)
    twin = np.where(votes.sum(1) > 0, votes.argmax(1), sol.start)
    runs = [run_policy([cfg] * EVAL_COPIES, p, EVAL_SLOTS, EVAL_SEED_BASE, warmup=EVAL_WARMUP)[0]
            for p in (policy, opt.TablePolicy(mdp, twin))]
    diff, half = mean_ci(runs[0].mean_queue - runs[1].mean_queue)
    estimate = opt.evaluate(mdp, twin).mean_queue + diff
    heuristic = opt.evaluate(mdp, opt.heuristic_start(mdp, "fcfs_fastest")).mean_queue
    report = (f"PPO mean queue {estimate:.4f} +- {half:.4f} (95%), "
              f"{estimate / best.mean_queue - 1:+.2%} from the optimum {best.mean_queue:.4f}; "
              f"best heuristic fcfs_fastest {heuristic:.4f} "
              f"({heuristic / best.mean_queue - 1:+.2%}); PPO's own mean "
              f"{runs[0].mean_queue.mean():.4f}; PPO left the optimum's choice in "
              f"{(started != sol.start[state]).mean():.1%} of the pilot's decisions; trained "
              f"{trained_s:.0f} s ({PPO_UPDATES} updates of {PPO_ENVS * PPO['rollout_steps']} "
              "steps)")
    print(report)
    # both runs start empty: the warm-up leaves the optimum's expected window this close to
    # its long-run value, so the start biases the comparison by less
    window = opt.window_mean(mdp, sol.start, EVAL_WARMUP, EVAL_SLOTS)
    assert abs(window / best.mean_queue - 1) < 0.005, (window, report)
    assert half < 0.02 * best.mean_queue, report       # precise well below the 5% asked
    assert estimate + half <= 1.05 * best.mean_queue, report

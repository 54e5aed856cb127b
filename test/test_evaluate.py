"""Evaluation (wms_scheduler.evaluation, ./wms evaluate): theory, seeds, batching, checkpoints,
bad input.

Theory tests compare a closed form with the 95% t interval over independent episodes,
widened to 1.5 half-widths (about 3 standard errors) so a seeded pass is not luck, and
each has a negative control that must fall outside the same tolerance.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sim_warehouse.config import load_preset
from sim_warehouse.theory import (
    service_means_s,
    slotted_rho,
    slotted_service_means_s,
    warehouse_analysis,
)
from wms_scheduler.evaluation import (
    EVAL_SEED_BASE,
    METRICS,
    evaluate,
    evaluation_seed,
    rho_of,
)
from wms_scheduler.policies import fcfs_fastest, make_policy
from wms_scheduler.policy_spec import resolve
from wms_scheduler.ppo import PPOConfig
from wms_scheduler.runner import run_policy
from wms_scheduler.trainer import WarehouseLearner, agent_policy, load_agent, train_seed
from wms_tools.cli import evaluate as cmd_evaluate

PAPER = load_preset("paper")
W1, W2 = PAPER[0], PAPER[1]
WIDEN = 1.5


def _within(est, value) -> bool:
    return abs(est.mean - value) <= WIDEN * est.half_width


# Theory ----------------------------------------------------------------------------------
def test_utilisation_and_throughput_match_closed_forms():
    # K identical robots, exponential service of mean m, decisions every delta seconds: a
    # task holds its robot for ceil(X / delta) slots, geometric with p = 1 - exp(-delta/m),
    # so in steady state (warm-up cut) utilisation = lam (delta / p) / K, exactly, for any
    # work-conserving policy, and throughput = arrival rate = lam.
    cfg = W1.replace(fleet=("AGV",) * 10, service_model="exponential",
                     rate_storage_per_min=2.0, rate_retrieval_per_min=2.0)
    m = float(service_means_s(cfg)[0])
    lam, delta, k = float(cfg.rate_per_s.sum()), cfg.slot_s, cfg.n_robots
    (res,) = evaluate([cfg], fcfs_fastest, episodes=200, seed=0, warmup=120)
    est = res.estimates
    assert res.slots == cfg.episode_slots - 120
    util = lam * delta / (1 - math.exp(-delta / m)) / k
    assert util == pytest.approx(lam * slotted_service_means_s(cfg)[0] / k, rel=1e-12)
    assert util == pytest.approx(slotted_rho(cfg), rel=1e-12)
    assert _within(est["utilization"], util)
    # negative controls: unslotted rho = lam m / K (2.7% lower) and a rate 10% off
    assert not _within(est["utilization"], lam * m / k)
    assert not _within(est["utilization"], 1.1 * util)
    for key in ("throughput_per_min", "arrival_rate_per_min"):
        assert _within(est[key], lam * 60)
        assert not _within(est[key], 1.1 * lam * 60)
    # a sane interval: positive, a few percent of the mean, narrower with more episodes
    assert 0 < est["utilization"].half_width < 0.03 * est["utilization"].mean
    (short,) = evaluate([cfg], fcfs_fastest, episodes=20, seed=0, warmup=120)
    assert short.estimates["utilization"].half_width > est["utilization"].half_width


def test_route_model_utilisation_is_the_slot_rounded_load():
    # The same identity under the route model: a task holds its robot for ceil(X / delta)
    # slots, X = route / v over the long-run route distribution (identical robots under
    # fcfs_fastest serve i.i.d. kinds), so utilisation = lam E[ceil(X / delta) delta] / K,
    # which is slotted_rho. Negative control: the load without the slot, 4% lower.
    cfg = W2.replace(fleet=("AGV",) * 10, rate_storage_per_min=4.0, rate_retrieval_per_min=4.0)
    (res,) = evaluate([cfg], fcfs_fastest, episodes=100, seed=0, warmup=120)
    util = res.estimates["utilization"]
    assert _within(util, slotted_rho(cfg))
    assert not _within(util, rho_of(cfg))
    assert slotted_rho(cfg) > rho_of(cfg) * 1.03


def test_time_average_queue_is_arrival_rate_times_wait():
    # Little's law, Lq = lambda W: the time integral of the number waiting is the total time
    # tasks wait, so the time average (queue after each decision held for the slot, plus
    # each arrival's wait to the slot's end) is the arrival rate times the mean wait, up to
    # the tasks still waiting when an episode ends. The after-decision count is not: it
    # misses about lambda slot_s / 2 tasks, far more than the interval on paper.yaml.
    for cfg, res in zip(PAPER, evaluate(PAPER, fcfs_fastest, episodes=30, seed=0)):
        est, s = res.estimates, res.samples
        little = float(cfg.rate_per_s.sum()) * est["mean_wait_s"].mean
        assert _within(est["time_avg_queue"], little), cfg.name
        assert not _within(est["time_avg_queue"], est["mean_queue"].mean), cfg.name
        # episode by episode, with the measured arrival rate: equal but for the end
        measured = s["arrival_rate_per_min"] / 60 * s["mean_wait_s"]
        np.testing.assert_allclose(s["time_avg_queue"], measured, atol=0.02)
        # the time average over a slot is the after-decision count plus the arrivals' share
        assert est["time_avg_queue"].mean - est["mean_queue"].mean == pytest.approx(
            float(cfg.rate_per_s.sum()) * cfg.slot_s / 2, rel=0.2)


def test_mean_queue_and_wait_obey_littles_law():
    # Slotted Little's law: a task arriving uniformly within a slot waits u ~ U(0, delta)
    # for the first decision and appears in the after-decision queue once per decision it
    # misses, (W - u) / delta times; so mean_queue = lam (E[W] - delta / 2), per episode
    # up to the tasks still waiting at its end. Loaded warehouses, so the queue is not ~0.
    cfgs = load_preset("paper_heavy")
    for cfg, res in zip(cfgs, evaluate(cfgs, fcfs_fastest, episodes=60, seed=0)):
        s = res.samples
        lam = s["arrival_rate_per_min"] / 60
        little = float(np.mean(lam * (s["mean_wait_s"] - cfg.slot_s / 2)))
        q = res.estimates["mean_queue"].mean
        assert q > 1.0, cfg.name
        assert abs(q - little) < 0.03 * q, cfg.name
        # negative control: forgetting the half slot before the first decision
        assert abs(q - float(np.mean(lam * s["mean_wait_s"]))) > 0.03 * q, cfg.name


def test_rho_is_analyze_rho():
    for cfg in load_preset("paper_heavy") + PAPER:
        assert rho_of(cfg) == pytest.approx(warehouse_analysis(cfg)["rho"], rel=1e-12)


# Seeds and batching --------------------------------------------------------------------
def test_evaluation_seeds_are_disjoint_from_training_seeds():
    assert EVAL_SEED_BASE == 1_000_000
    train = {train_seed(s, w) for s in range(1000) for w in range(1, 10)}
    evals = {evaluation_seed(s, g) for s in range(200) for g in range(5)}
    assert len(evals) == 1000                  # distinct per (seed, engine)
    assert min(evals) >= EVAL_SEED_BASE > max(train)
    with pytest.raises(ValueError, match="seed"):
        evaluation_seed(-1)
    # and the engine really runs on that seed: the same numbers as run_policy with it
    (res,) = evaluate([W1], fcfs_fastest, episodes=4, seed=3)
    assert res.engine_seed == evaluation_seed(3, 0)
    direct, _ = run_policy([W1] * 4, fcfs_fastest, W1.episode_slots, evaluation_seed(3, 0))
    np.testing.assert_array_equal(res.samples["mean_queue"], direct.mean_queue)
    np.testing.assert_array_equal(res.samples["utilization"], direct.utilization)


def test_same_seed_same_numbers_other_seed_other_numbers():
    a = evaluate(PAPER, fcfs_fastest, episodes=4, seed=5)
    b = evaluate(PAPER, fcfs_fastest, episodes=4, seed=5)
    c = evaluate(PAPER, fcfs_fastest, episodes=4, seed=6)
    for x, y, z in zip(a, b, c):
        for k in METRICS:
            np.testing.assert_array_equal(x.samples[k], y.samples[k])
        assert not np.array_equal(x.samples["arrival_rate_per_min"],
                                  z.samples["arrival_rate_per_min"])


def test_policies_see_the_same_arrivals_and_mixed_batches_split_correctly():
    longest = make_policy("longest_queue", W1.layout)
    fcfs = evaluate(PAPER[:2], fcfs_fastest, episodes=4, seed=0)
    other = evaluate(PAPER[:2], longest, episodes=4, seed=0)
    # common random numbers: the route model draws arrivals only
    for f, n in zip(fcfs, other):
        np.testing.assert_array_equal(f.samples["arrival_rate_per_min"],
                                      n.samples["arrival_rate_per_min"])
        assert not np.array_equal(f.samples["mean_wait_s"], n.samples["mean_wait_s"])
    # one batch, a policy per configuration: each row block behaves as if alone
    mixed = evaluate(PAPER[:2], [fcfs_fastest, longest], episodes=4, seed=0)
    for k in METRICS:
        np.testing.assert_array_equal(mixed[0].samples[k], fcfs[0].samples[k])
        np.testing.assert_array_equal(mixed[1].samples[k], other[1].samples[k])


def test_configurations_of_other_fleet_sizes_get_their_own_engine():
    small = W1.replace(fleet=("AGV",) * 4 + ("AMR",) * 3)
    res = evaluate([W1, small, W2], fcfs_fastest, episodes=3, seed=2)
    assert [r.config for r in res] == [W1, small, W2]
    assert [r.engine_seed for r in res] == [evaluation_seed(2, g) for g in (0, 1, 0)]
    alone = evaluate([W1, W2], fcfs_fastest, episodes=3, seed=2)
    np.testing.assert_array_equal(res[2].samples["mean_queue"], alone[1].samples["mean_queue"])
    with pytest.raises(ValueError, match="warmup"):
        evaluate([W1], fcfs_fastest, episodes=2, warmup=W1.episode_slots)
    with pytest.raises(ValueError, match="episodes"):
        evaluate([W1], fcfs_fastest, episodes=0)


# Checkpoints ---------------------------------------------------------------------------
def _checkpoint(path, cfg):
    tiny = PPOConfig(rollout_steps=16, minibatch_size=16, update_epochs=1, hidden=(16, 16))
    learner = WarehouseLearner.create(cfg, 2, 0, tiny)
    learner.rollout_and_update()
    learner.save(path)
    return path


def _cli(capsys, *argv):
    rc = cmd_evaluate.main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.mark.slow
def test_checkpoint_round_trip_through_the_command(tmp_path, capsys):
    ckpt = _checkpoint(tmp_path / "warehouse_1" / "checkpoint.pt", W1)
    _checkpoint(tmp_path / "warehouse_2" / "checkpoint.pt", W2)
    rc, out, _ = _cli(capsys, "--policy", str(ckpt), "--warehouse", "1", "--episodes", "3",
                      "--seed", "1", "--json")
    assert rc == 0
    doc = json.loads(out)
    (w,) = doc["warehouses"]
    assert w["warehouse"] == "warehouse_1" and w["engine_seed"] == evaluation_seed(1, 0)
    assert w["policy_source"] == {"kind": "checkpoint", "name": str(ckpt),
                                  "trained_on": "warehouse_1"}
    assert set(METRICS) <= set(w) and w["episodes"] == 3
    # the command's numbers are the core's with the same agent
    agent, state = load_agent(ckpt)
    (res,) = evaluate([W1], agent_policy(agent, state["observation"], W1.layout),
                      episodes=3, seed=1)
    for k in METRICS:
        assert w[k]["mean"] == pytest.approx(res.estimates[k].mean, rel=1e-12)
        assert w[k]["ci_half_width"] == pytest.approx(res.estimates[k].half_width, rel=1e-12)
    # a run directory: each warehouse its own checkpoint; warehouse 1 as above
    rc, out, _ = _cli(capsys, "--policy", str(tmp_path), "--warehouse", "1", "--episodes",
                      "3", "--seed", "1", "--json")
    assert rc == 0 and json.loads(out)["warehouses"][0]["mean_queue"] == w["mean_queue"]
    pols, sources = resolve(str(tmp_path), PAPER[:2])
    assert [s.trained_on for s in sources] == ["warehouse_1", "warehouse_2"]
    assert pols[0] is not pols[1]
    rc, _, err = _cli(capsys, "--policy", str(tmp_path), "--episodes", "2")
    assert rc == 2 and "warehouse_3/checkpoint.pt" in err and "no such file" in err


def test_checkpoint_of_another_fleet_size_is_refused(tmp_path, capsys):
    small = W1.replace(fleet=("AGV",) * 4 + ("AMR",) * 2 + ("cobot",) * 2)
    ckpt = _checkpoint(tmp_path / "small.pt", small)
    rc, out, err = _cli(capsys, "--policy", str(ckpt), "--warehouse", "1", "--episodes", "2")
    assert rc == 2 and out == ""
    assert err.count("\n") == 1 and "robots 8, not 10" in err and "small.pt" in err


# Bad input, warnings, help --------------------------------------------------------------
@pytest.mark.parametrize("argv, says", [
    (["--policy", "fcfs"], "'fcfs': unknown: not a heuristic"),
    (["--policy", "missing.pt"], "no such file"),
    (["--policy", "CORRUPT"], "unreadable"),
    (["--policy", "fcfs_fastest", "--rates", "a,b"], "--rates: 'a,b'"),
    (["--policy", "fcfs_fastest", "--rates=-1,2"], "rate_storage_per_min: -1.0"),
    (["--policy", "fcfs_fastest", "--rates", "1"], "--rates: '1'"),
    (["--policy", "fcfs_fastest", "--warehouse", "9"], "--warehouse: 9"),
    (["--policy", "fcfs_fastest", "--episodes", "0"], "--episodes: 0"),
    (["--policy", "fcfs_fastest", "--seed", "-1"], "--seed: -1"),
    (["--policy", "fcfs_fastest", "--warmup", "720"], "--warmup: 720"),
    (["--policy", "fcfs_fastest", "--preset", "nope"], "preset: 'nope'"),
    (["--policy", "fcfs_fastest", "--episodes", "x"], "invalid int value"),
    (["--episodes", "2"], "--policy"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, argv, says):
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint at all")
    argv = [str(corrupt) if a == "CORRUPT" else a for a in argv]
    rc, out, err = _cli(capsys, *argv)
    assert rc == 2 and out == ""
    lines = err.strip().splitlines()
    assert says in lines[-1]
    if argv[0] == "--policy" and "x" not in argv:   # argparse's own errors print usage first
        assert len(lines) == 1 and lines[0].startswith("wms evaluate: ")


def test_unstable_rates_warn_with_rho(capsys):
    rc, out, err = _cli(capsys, "--policy", "fcfs_fastest", "--warehouse", "1", "--rates",
                        "6,6", "--episodes", "2", "--json")
    assert rc == 0
    (w,) = json.loads(out)["warehouses"]
    rho = rho_of(W1.replace(rate_storage_per_min=6.0, rate_retrieval_per_min=6.0))
    assert w["rho"] == pytest.approx(rho) and rho > 1 and not w["stable"]
    assert w["theory"]["ctmc_lq"] is None
    assert f"rho = {rho:.2f}" in err and "unstable" in err and w["warnings"]
    # stable rates: no warning; one episode: no interval (null, not NaN, in JSON)
    rc, out, err = _cli(capsys, "--policy", "fcfs_fastest", "--warehouse", "2",
                        "--episodes", "1", "--json")
    (w,) = json.loads(out)["warehouses"]
    assert rc == 0 and err == "" and w["warnings"] == [] and w["stable"]
    assert w["mean_queue"]["ci_half_width"] is None


def test_help_documents_every_json_key_and_the_table_prints(capsys):
    rc, out, _ = _cli(capsys, "--help")
    assert rc == 0
    for key in [*METRICS, "ci_half_width", "engine_seed", "policy_source", "rho", "warnings",
                "theory", "rates_override"]:
        assert key in out, key
    rc, out, _ = _cli(capsys, "--policy", "longest_queue", "--episodes", "2")
    assert rc == 0 and "warehouse_3" in out
    # which queue is which, and theory beside the time average; an 80-column terminal
    assert "queue after decision" in out and "queue, time average" in out
    assert "theory Lq: eq 7" in out and "compare it with the time average" in out
    assert max(len(line) for line in out.splitlines()) <= 80


def test_against_gives_the_paired_difference_per_episode(capsys):
    def run(*extra):
        assert cmd_evaluate.main(["--policy", "fcfs_fastest", "--preset", "paper_heavy",
                                  "--episodes", "6", "--json", *extra]) == 0
        return json.loads(capsys.readouterr().out)["warehouses"]

    alone, nearest = run(), run("--against", "nearest")
    itself = run("--against", "fcfs_fastest")
    for a, b, c in zip(alone, nearest, itself):
        assert c["minus_against"]["mean_queue"]["mean"] == 0.0     # the same episodes
        d = b["minus_against"]["mean_queue"]
        assert d["mean"] > 0 and d["ci_half_width"] > 0      # nearest queues less here
        assert b["mean_queue"] == a["mean_queue"]            # --against changes nothing else

"""The WMS side of the rounds (fed_server.client_rounds): Omega, send, resend, versions.

No ROS and no torch: updates are small named arrays, the server is FedServerCore.
"""

from __future__ import annotations

import numpy as np
import pytest

from fed_server.client import make_update
from fed_server.client_rounds import ClientRounds, Sync
from fed_server.rounds import FedConfig, FedServerCore, RoundAnnouncement
from fed_server.weights import Architecture

ARRAYS = {"policy.0.weight": np.arange(6, dtype=np.float32).reshape(2, 3),
          "value.0.bias": np.ones(1, np.float32)}
ARCH = Architecture.of(ARRAYS, "test-mlp")


def ann(round_: int, selected=(1, 2), local_epochs: int = 1,
        deadline: float = 100.0) -> RoundAnnouncement:
    return RoundAnnouncement(round_, tuple(selected), deadline, local_epochs, "mean")


def update(m: int, round_: int):
    return make_update(ARRAYS, ARCH.id, m, round_, 10, None)


def synced(rounds: ClientRounds) -> Sync:
    """The local epochs of the announced round, ended."""
    for _ in range(rounds.announcement.local_epochs - 1):
        assert rounds.epoch_done() is None
    sync = rounds.epoch_done()
    assert sync is not None
    return sync


def test_omega_epochs_end_in_one_sync_then_counting_starts_again():
    rounds = ClientRounds(1)
    rounds.announce(ann(0, local_epochs=3))
    assert [rounds.epoch_done() for _ in range(2)] == [None, None]
    assert rounds.epoch_done() == Sync(0, True)
    assert rounds.epochs == 0
    rounds.announce(ann(1, local_epochs=3))
    assert [rounds.epoch_done() for _ in range(2)] == [None, None]
    assert rounds.epoch_done() == Sync(1, True)


def test_omega_comes_from_the_newest_announcement():
    rounds = ClientRounds(1)
    rounds.announce(ann(0, local_epochs=4))
    assert rounds.epoch_done() is None
    rounds.announce(ann(0, local_epochs=2))  # re-announced with another Omega
    assert rounds.epoch_done() == Sync(0, True)


def test_the_sync_is_on_the_newest_announced_round():
    rounds = ClientRounds(3)
    rounds.announce(ann(4, selected=(3,)))
    rounds.announce(ann(5, selected=(1,)))  # the server went on: round 5 does not select 3
    assert rounds.epoch_done() == Sync(5, False)


def test_no_epoch_counts_before_any_announcement():
    rounds = ClientRounds(1)
    with pytest.raises(ValueError, match="no round announced"):
        rounds.epoch_done()
    assert rounds.epochs == 0


def test_not_selected_sends_nothing():
    rounds = ClientRounds(3)
    rounds.announce(ann(0, selected=(1, 2)))
    sync = rounds.epoch_done()
    assert sync == Sync(0, False)
    with pytest.raises(ValueError, match="not selected"):
        rounds.send(update(3, 0))
    assert rounds.sent is None


def test_an_update_of_another_round_is_not_sent():
    rounds = ClientRounds(1)
    rounds.announce(ann(2))
    synced(rounds)
    with pytest.raises(ValueError, match="round 1, synced on round 2"):
        rounds.send(update(1, 1))
    assert rounds.sent is None


def test_nothing_is_sent_before_the_epochs_end():
    rounds = ClientRounds(1)
    rounds.announce(ann(0, local_epochs=2))
    assert rounds.epoch_done() is None
    with pytest.raises(ValueError, match="not selected"):
        rounds.send(update(1, 0))


def test_a_reannounced_round_resends_the_same_update_once_per_announcement():
    rounds = ClientRounds(1)
    assert rounds.announce(ann(0)) is None  # nothing sent yet
    synced(rounds)
    sent = rounds.send(update(1, 0))
    assert rounds.announce(ann(0)) is sent  # the server restarted inside round 0
    assert rounds.epochs == 0, "a re-announcement starts no new epochs"
    assert rounds.announce(ann(1)) is None  # the next round: nothing to resend
    assert rounds.announce(ann(0, selected=(2,))) is None  # not selected: not asked for it


def test_an_announcement_is_taken_only_when_it_is_news():
    rounds = ClientRounds(1)
    assert rounds.stale(ann(0), None) is None   # nothing held yet: any round
    assert rounds.stale(ann(2), 3).code == "stale_round", "version 3 came of round 2: over"
    assert rounds.stale(ann(3), 3) is None
    assert rounds.stale(ann(9), 3) is None, "rounds without updates keep the version"
    rounds.announce(ann(3))
    synced(rounds)
    sent = rounds.send(update(1, 3))
    replay = ann(3)   # the same announcement again
    assert rounds.stale(replay, 3).code == "stale_round", "a replay: no resend"
    assert rounds.stale(ann(2, deadline=500.0), 3).code == "stale_round"
    restarted = ann(3, deadline=160.0)   # the server restarted inside round 3
    assert rounds.stale(restarted, 3) is None and rounds.announce(restarted) is sent
    assert rounds.stale(ann(4, deadline=50.0), 4) is None, "a later round, any deadline"


def test_the_round_is_over_when_the_next_is_announced():
    rounds = ClientRounds(1)
    assert not rounds.announced(0)
    rounds.announce(ann(3))
    sync = synced(rounds)
    assert rounds.announced(3) and not rounds.announced(sync.next_round)
    rounds.announce(ann(4))
    assert rounds.announced(sync.next_round)


def test_a_selected_warehouse_waits_for_version_n_plus_1():
    sync = Sync(round=4, selected=True)
    assert sync.global_version == 5
    assert not sync.takes(4), "the version held before the round is not its result"
    assert not sync.takes(0)
    assert sync.takes(5) and sync.takes(6)
    assert not Sync(round=4, selected=False).takes(5), "an unselected one loads nothing"


def test_versions_line_up_with_the_servers_rounds():
    core = FedServerCore([1, 2, 3], ARCH, FedConfig(m_bar=2, local_epochs=2, seed=1),
                         initial_weights=ARRAYS)
    clients = {m: ClientRounds(m) for m in (1, 2, 3)}
    held = {m: 0 for m in clients}  # every one starts from version 0
    for _ in range(3):
        announcement = core.start_round(0.0)
        syncs = {}
        for m, rounds in clients.items():
            assert rounds.announce(announcement) is None
            syncs[m] = synced(rounds)
            if syncs[m].selected:
                assert core.receive(rounds.send(update(m, syncs[m].round)), 0.0) is None
        assert [m for m, s in syncs.items() if s.selected] == list(announcement.selected)
        result = core.finish_round(0.0)
        version = result.global_weights.round
        for m, sync in syncs.items():
            assert not sync.takes(held[m])
            assert sync.takes(version) == sync.selected
            if sync.takes(version):
                held[m] = version
        assert version == announcement.round + 1

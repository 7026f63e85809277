"""WeightsFollower (services/actor/weights_follower.py): a worker follows one learner incarnation at a time
(issue 8, part 4). Checked against a naive reference of the rule on random reply sequences, and on the
scenarios it exists for: a rogue's huge version under a made-up incarnation, once or on every sync, and a
resumed learner (a new incarnation at a lower version)."""

from __future__ import annotations

from dataclasses import dataclass

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.actor.weights_follower import PATIENCE, Offer, WeightsFollower

pytestmark = pytest.mark.unit

HUGE = 2**62 - 1
LEARNER, RESUMED, ROGUE, ROGUE2 = (
    "1111111111111111",
    "2222222222222222",
    "0000000000000000",
    "ffffffffffffffff",
)


class NaiveFollower:
    """The rule as the docs word it, over the whole history: a list of "heard from the followed
    incarnation" flags, one per sync since it was followed."""

    def __init__(self, patience: int):
        self.patience = patience
        self.incarnation: str | None = None
        self.version = -1
        self.heard: list[bool] = []
        self.stale = 0
        self.switches = 0

    def sync(self, offers: list[Offer]) -> Offer | None:
        if self.incarnation is not None:
            mine = [o for o in offers if o.incarnation == self.incarnation]
            self.stale += sum(1 for o in mine if o.full and o.version <= self.version)
            newer = sorted((o for o in mine if o.full and o.version > self.version), key=lambda o: o.version)
            if newer:
                self.version = newer[-1].version
                self.heard.append(True)
                return newer[-1]
            self.heard.append(any(not o.full and o.version == self.version for o in mine))
            if self.heard[-1]:
                return None
            last = self.heard[-self.patience :]
            if len(last) < self.patience or any(last):
                return None
        others = [o for o in offers if o.full and o.incarnation != self.incarnation]
        if not others:
            return None
        pick = sorted(others, key=lambda o: (o.version, o.incarnation))[0]
        if self.incarnation is not None:
            self.switches += 1
        self.incarnation, self.version, self.heard = pick.incarnation, pick.version, []
        return pick


offer_st = st.builds(
    Offer,
    incarnation=st.sampled_from([LEARNER, RESUMED, ROGUE]),
    version=st.one_of(st.integers(0, 8), st.just(HUGE)),
    full=st.booleans(),
)


@settings(max_examples=400)
@given(st.lists(st.lists(offer_st, max_size=4), max_size=40), st.integers(1, 4))
def test_the_follower_decides_as_the_naive_reference(syncs: list[list[Offer]], patience: int) -> None:
    ours, ref = WeightsFollower(patience), NaiveFollower(patience)
    for offers in syncs:
        assert ours.sync(list(offers)) == ref.sync(list(offers))
        assert (ours.incarnation, ours.version) == (ref.incarnation, ref.version)
        assert ours.request() == (ref.incarnation or "", ref.version)
    assert ours.counters["rejected.weights_stale"] == ref.stale
    assert ours.counters["weights_incarnation_switches"] == ref.switches


@settings(max_examples=300)
@given(st.lists(st.lists(offer_st, max_size=4), max_size=40))
def test_versions_only_grow_within_an_incarnation(syncs: list[list[Offer]]) -> None:
    f = WeightsFollower()
    for offers in syncs:
        before = (f.incarnation, f.version)
        taken = f.sync(offers)
        if taken is not None and taken.incarnation == before[0]:
            assert taken.version > before[1]
        if taken is None:
            assert (f.incarnation, f.version) == before


@settings(max_examples=300)
@given(st.lists(st.lists(offer_st, max_size=6), max_size=30))
def test_what_a_sync_takes_is_one_of_the_offers_keep_kept(syncs: list[list[Offer]]) -> None:
    """The worker holds on to the contents of only the replies `keep` kept (at most two per sync)."""
    f = WeightsFollower()
    for offers in syncs:
        kept: dict[str, Offer] = {}
        for o in offers:
            f.keep(o, kept)
        assert len(kept) <= 2
        taken = f.sync(offers)
        assert taken is None or any(taken is k for k in kept.values())


# ---- scenarios: a learner that answers as the real one does -----------------------------------------
@dataclass
class Learner:
    incarnation: str
    version: int = 1

    def answer(self, request: tuple[str, int]) -> Offer:
        have_incarnation, have_version = request
        if have_incarnation == self.incarnation and have_version >= self.version:
            return Offer(self.incarnation, self.version, full=False)  # NotModified
        return Offer(self.incarnation, self.version)


def run_syncs(f: WeightsFollower, n: int, learner: Learner | None, rogue: Offer | None = None,
              publish: bool = True) -> list[tuple[str | None, int]]:  # fmt: skip
    """n syncs; the learner publishes a new version before each (unless not `publish`); the rogue (if any)
    answers each with its reply. Returns (incarnation, version) held after each."""
    held = []
    for _ in range(n):
        if learner is not None and publish:
            learner.version += 1
        offers = [] if learner is None else [learner.answer(f.request())]
        if rogue is not None:
            offers.insert(0, rogue)
        f.sync(offers)
        held.append((f.incarnation, f.version))
    return held


@pytest.mark.parametrize("start", ["rogue first", "together", "learner first"])
def test_a_rogue_that_answers_once_then_goes_quiet_holds_the_worker_at_most_patience_syncs(
    start: str,
) -> None:
    f, learner = WeightsFollower(), Learner(LEARNER)
    rogue = Offer(ROGUE, HUGE)
    if start == "rogue first":  # the worker's first sync heard only the rogue: it followed it
        f.sync([rogue])
        assert (f.incarnation, f.version) == (ROGUE, HUGE)
    elif start == "together":  # both at the first sync: the lower version is taken
        f.sync([rogue, learner.answer(f.request())])
        assert f.incarnation == LEARNER
    else:
        run_syncs(f, 3, learner)
        f.sync([rogue, learner.answer(f.request())])  # the followed one answered: the rogue is ignored
        assert f.incarnation == LEARNER
    held = run_syncs(f, PATIENCE, learner)
    assert held[-1] == (LEARNER, learner.version)
    held = run_syncs(f, 10, learner)
    assert held == [(LEARNER, v) for v in range(learner.version - 9, learner.version + 1)]


@pytest.mark.parametrize("first", [True, False])
def test_a_rogue_that_keeps_answering_beside_the_learner_cannot_hold_the_worker(first: bool) -> None:
    """The same huge-version reply on every sync: stale once followed, so no sign of life; the worker
    follows the learner within PATIENCE syncs and never leaves it again."""
    f, learner = WeightsFollower(), Learner(LEARNER)
    rogue = Offer(ROGUE, HUGE)
    if first:
        f.sync([rogue])
    held = run_syncs(f, 50, learner, rogue)
    assert held[PATIENCE - 1] == (LEARNER, learner.version - 50 + PATIENCE)
    assert all(h[0] == LEARNER for h in held[PATIENCE - 1 :])
    assert [v for _, v in held[PATIENCE:]] == list(
        range(learner.version - 50 + PATIENCE + 1, learner.version + 1)
    )
    assert f.counters["weights_incarnation_switches"] == (1 if first else 0)
    if first:
        assert f.counters["rejected.weights_stale"] == PATIENCE  # then it is another incarnation's


def test_an_idle_learner_keeps_its_worker_beside_a_rogue() -> None:
    """A learner that publishes nothing new answers NotModified: a sign of life, so the worker stays."""
    f, learner = WeightsFollower(), Learner(LEARNER, version=5)
    run_syncs(f, 1, learner, publish=False)
    held = run_syncs(f, 20, learner, Offer(ROGUE, HUGE), publish=False)
    assert set(held) == {(LEARNER, 5)} and f.counters["weights_incarnation_switches"] == 0


def test_two_rogues_one_after_the_other_each_hold_at_most_patience_syncs() -> None:
    f, learner = WeightsFollower(), Learner(LEARNER)
    f.sync([Offer(ROGUE, HUGE)])
    run_syncs(f, PATIENCE, learner, Offer(ROGUE2, HUGE))  # another rogue beside the learner
    assert f.incarnation == LEARNER
    run_syncs(f, 5, learner, Offer(ROGUE2, HUGE - 1))
    assert (f.incarnation, f.version) == (LEARNER, learner.version)


def test_a_resumed_learner_at_a_lower_version_is_followed_within_patience_syncs() -> None:
    f = WeightsFollower()
    old = Learner(LEARNER, version=500)
    run_syncs(f, 5, old)
    assert (f.incarnation, f.version) == (LEARNER, 505)
    new = Learner(RESUMED, version=3)  # the old one is gone, the resumed one answers at once
    held = run_syncs(f, PATIENCE, new)
    assert held[: PATIENCE - 1] == [(LEARNER, 505)] * (PATIENCE - 1)
    assert held[-1] == (RESUMED, new.version)
    assert run_syncs(f, 2, new)[-1] == (RESUMED, new.version)
    assert f.counters["weights_incarnation_switches"] == 1


def test_a_learner_back_after_a_long_silence_is_followed_at_once() -> None:
    f = WeightsFollower()
    run_syncs(f, 2, Learner(LEARNER))
    run_syncs(f, PATIENCE + 2, None)  # nobody answers
    new = Learner(RESUMED, version=1)
    assert run_syncs(f, 1, new) == [(RESUMED, 2)]


def test_the_followed_incarnation_is_preferred_and_stale_replies_are_counted() -> None:
    f = WeightsFollower()
    f.sync([Offer(LEARNER, 4)])
    assert f.sync([Offer(RESUMED, 9), Offer(LEARNER, 3), Offer(LEARNER, 4), Offer(LEARNER, 6)]) == Offer(
        LEARNER, 6
    )
    assert f.counters["rejected.weights_stale"] == 2
    assert f.sync([Offer(RESUMED, 9), Offer(LEARNER, 6, full=False)]) is None  # NotModified: heard
    assert f.quiet == 0
    assert f.sync([Offer(RESUMED, 9), Offer(LEARNER, 5, full=False)]) is None  # not for what it holds
    assert f.quiet == 1


def test_patience_must_be_positive() -> None:
    with pytest.raises(ValueError):
        WeightsFollower(0)

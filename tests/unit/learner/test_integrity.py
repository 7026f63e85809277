"""debug.integrity (issue 33): stamps cut as fragments are, kept by a shard with its rows, carried by the
wire, and the learner's audit against a naive row-by-row reference; it must catch a row assembled from two
senders' rows, a wrong done or discount, and a row stamped with another step."""

from __future__ import annotations

import numpy as np
import pytest

from services.actor.rollout import FragmentBuffer
from services.learner.feed.integrity import TransitionAudit
from services.replay.buffer import ReplayShard
from shared.nstep import NStepAccumulator, nstep_episode
from shared.protocol.fast_codecs import decode_fragment, decode_sample_reply, encode_fragment
from shared.protocol.messages import (
    ExperienceFragment,
    RunSpec,
    SampleBatch,
    decode_message,
)
from shared.protocol.stamps import NO_STAMP, episode_stamps, no_stamps, sender_key
from shared.protocol.transitions import COLUMNS, RowChunks, pack_columns, random_columns, row_layout
from shared.protocol.wire import WireError

pytestmark = pytest.mark.unit

OBS, ACT, N, GAMMA = 4, 2, 3, 0.9
SPEC = RunSpec(OBS, ACT)


def _episode(rng: np.random.Generator, steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    obs = rng.standard_normal((steps + 1, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (steps, ACT)).astype(np.float32)
    rew = rng.standard_normal(steps).astype(np.float32)
    return obs, act, rew


def _stream(obs, act, rew, terminated: bool, key: int, episode: int, size: int):
    """A worker's path: NStepAccumulator -> FragmentBuffer, with RowChunks cutting the stamps beside it."""
    acc, frags, chunks = NStepAccumulator(N, GAMMA, OBS, ACT), FragmentBuffer(size), RowChunks(size)
    out, step = [], 0
    for t in range(len(rew)):
        last = t == len(rew) - 1
        rows = acc.push(
            obs[t], act[t], float(rew[t]), obs[t + 1], terminated and last, last and not terminated
        )
        n = int(rows["reward"].shape[0])
        ready = frags.add(rows)
        cut = chunks.add(episode_stamps(key, episode, step, n))
        step += n
        assert len(ready) == len(cut)
        out += [(f.block, s) for f, s in zip(ready, cut, strict=True)]
    rest, rest_stamps = frags.flush(), chunks.flush()
    assert (rest is None) == (rest_stamps is None)
    if rest is not None:
        out.append((rest.block, rest_stamps))
    return out


def naive_check(audit_rows: dict, rows: np.ndarray, stamps: np.ndarray) -> list[bool]:
    """True per row that equals (to float32 rounding) the row its stamp names; rows of unknown episodes
    or without a stamp count as fine."""
    ok = []
    for row, (key, ep, step) in zip(rows, stamps, strict=True):
        want = audit_rows.get((int(key), int(ep)))
        if key < 0 or want is None:
            ok.append(True)
            continue
        ok.append(0 <= step < len(want) and all(abs(float(a) - float(b)) <= 1e-6 + 1e-5 * abs(float(b))
                                                  for a, b in zip(row, want[step], strict=True)))  # fmt: skip
    return ok


def test_stamps_are_cut_as_the_fragment_buffer_cuts_rows() -> None:
    rng = np.random.default_rng(0)
    obs, act, rew = _episode(rng, 23)
    frags = _stream(obs, act, rew, True, key=5, episode=1, size=7)
    assert [len(b) for b, _ in frags] == [7, 7, 7, 2]
    stamps = np.concatenate([s for _, s in frags])
    np.testing.assert_array_equal(stamps[:, 2], np.arange(23))
    assert (stamps[:, 0] == 5).all() and (stamps[:, 1] == 1).all()
    with pytest.raises(ValueError, match="size"):
        RowChunks(0)


def test_sender_key_is_stable_non_negative_and_tells_incarnations_apart() -> None:
    a = sender_key("actor0.w1", "0123456789abcdef")
    assert a == sender_key("actor0.w1", "0123456789abcdef") and 0 <= a < 2**63
    assert a != sender_key("actor0.w1", "fedcba9876543210") and a != sender_key(
        "actor0.w2", "0123456789abcdef"
    )


@pytest.mark.parametrize("terminated", [True, False])
def test_clean_streams_of_many_senders_pass_and_match_the_naive_check(terminated: bool) -> None:
    rng = np.random.default_rng(1)
    audit = TransitionAudit(OBS, ACT, N, GAMMA)
    blocks, stamps = [], []
    for sender in range(30):
        key = sender_key(f"a.w{sender}", "0" * 16)
        for episode in (1, 2):
            obs, act, rew = _episode(rng, int(rng.integers(1, 40)))
            audit.add_episode(key, episode, obs, act, rew, terminated)
            for b, s in _stream(obs, act, rew, terminated, key, episode, 50):
                blocks.append(b)
                stamps.append(s)
    rows, st = np.concatenate(blocks), np.concatenate(stamps)
    pick = rng.permutation(len(rows))[:512]
    found = audit.check(rows[pick], st[pick])
    assert found.checked == 512 and not found.mismatches and found.held == 0
    assert all(naive_check(audit._rows, rows[pick], st[pick]))


def _two_senders():
    rng = np.random.default_rng(2)
    audit = TransitionAudit(OBS, ACT, N, GAMMA)
    out = {}
    for name in ("a", "b"):
        key = sender_key(name, "0" * 16)
        obs, act, rew = _episode(rng, 20)
        audit.add_episode(key, 1, obs, act, rew, True)
        (block, st), *_ = _stream(obs, act, rew, True, key, 1, 20)
        out[name] = (block.copy(), st)
    return audit, out


@pytest.mark.parametrize(
    ("fault", "column"),
    [
        ("next_obs of another sender", "next_obs"),
        ("obs of another sender", "obs"),
        ("done flipped", "done"),
        ("discount of a tail", "discount"),
        ("reward over the wrong steps", "reward"),
    ],
)
def test_each_kind_of_fault_is_caught_and_named(fault: str, column: str) -> None:
    audit, s = _two_senders()
    (a, st), (b, _) = s["a"], s["b"]
    span = slice(*row_layout(OBS, ACT)[column])
    bad = a.copy()
    i = 5
    if fault.endswith("another sender"):
        bad[i, span] = b[i, span]
    elif column == "done":
        bad[i, span] = 1.0 - bad[i, span]
    elif column == "discount":
        bad[i, span] = GAMMA  # a full window claims a 1-step tail's discount
    else:
        bad[i, span] = a[i + 1, span]
    found = audit.check(bad, st)
    assert len(found.mismatches) == 1 and found.mismatches[0].startswith(f"{column} differ from step {i} ")
    assert naive_check(audit._rows, bad, st).count(False) == 1


def test_a_row_stamped_with_another_step_or_past_the_end_is_caught() -> None:
    audit, s = _two_senders()
    a, st = s["a"]
    shifted = st.copy()
    shifted[3, 2] = 4
    assert (
        audit.check(a, shifted)
        .mismatches[0]
        .endswith("differ from step 4 of sender " + f"{st[0, 0]:x} episode 1")
    )
    shifted[3, 2] = 99
    assert "which has 20 rows" in audit.check(a, shifted).mismatches[0]


def test_rows_of_episodes_not_yet_arrived_are_held_and_checked_when_they_come() -> None:
    rng = np.random.default_rng(8)
    audit = TransitionAudit(OBS, ACT, N, GAMMA, max_held_rows=30)
    key = sender_key("c", "0" * 16)
    obs, act, rew = _episode(rng, 20)
    (rows, st), *_ = _stream(obs, act, rew, True, key, 1, 20)
    bad = rows.copy()
    bad[4, -1] = 0.5  # a discount no row of this episode has
    st2 = st.copy()
    st2[15:] = NO_STAMP
    found = audit.check(bad, st2)
    assert (found.held, found.unstamped, found.checked, found.mismatches) == (15, 5, 0, [])
    assert audit.held_rows == 15
    later = audit.add_episode(key, 1, obs, act, rew, True)
    assert later.checked == 15 and later.mismatches == [
        f"discount differ from step 4 of sender {key:x} episode 1"
    ]
    assert audit.held_rows == 0
    # Beyond max_held_rows the oldest episode's held rows are given up, counted.
    for ep in range(2, 5):
        audit.check(rows, episode_stamps(key, ep, 0, 20))
    assert audit.held_rows <= 30
    with pytest.raises(ValueError, match="stamps"):
        audit.check(rows, st[:3])


def test_the_audit_forgets_the_oldest_episodes_beyond_its_bound() -> None:
    audit = TransitionAudit(OBS, ACT, N, GAMMA, max_episodes=2)
    rng = np.random.default_rng(3)
    for ep in range(3):
        assert audit.add_episode(1, ep, *_episode(rng, 4), True).checked == 0
    assert len(audit) == 2 and (1, 0) not in audit._rows


# ---- the shard keeps stamps with its rows --------------------------------------------------------------
def _shard(stamped: bool = True) -> ReplayShard:
    return ReplayShard(capacity=40, obs_dim=OBS, act_dim=ACT, demo_capacity=8, der_enabled=True, seed=0,
                       stamped=stamped)  # fmt: skip


def test_a_stamped_shard_samples_each_row_with_its_own_stamp_across_ring_wraps() -> None:
    rng = np.random.default_rng(4)
    shard = _shard()
    shard.load_human_demos([nstep_episode(*_episode(rng, 3), True, N, GAMMA)])
    for k in range(9):  # 9 x 7 rows through a ring of 32: it wraps twice
        cols = random_columns(rng, OBS, ACT, 7)
        cols["reward"][:] = 100 * k + np.arange(7)  # identifies the row
        stamps = episode_stamps(11, k, 0, 7)
        if k % 3 == 0:
            shard.add_rows([pack_columns(cols).block], [stamps])
        elif k % 3 == 1:
            shard.add(cols, stamps=stamps)
        else:  # unstamped rows (e.g. the compiled path) overwrite older stamps with NO_STAMP
            block = pack_columns(cols).block
            shard.add_from_buffer(np.frombuffer(block.tobytes(), np.uint8), [0], [7])
    episode = nstep_episode(*_episode(rng, 5), True, N, GAMMA)
    shard.add_demo_episode(episode, stamps=episode_stamps(12, 3, 0, 5))
    cols, extra = shard.sample_packed(256)
    for reward, src, (key, ep, step) in zip(cols["reward"], extra["source"], extra["stamps"], strict=True):
        if key == 11:
            assert reward == 100 * ep + step
        elif key == 12:
            assert src == 2 and ep == 3 and 0 <= step < 5
        else:
            assert key == NO_STAMP and (src == 1 or int(reward) // 100 % 3 == 2)


def test_an_unstamped_shard_samples_no_stamps() -> None:
    shard = _shard(stamped=False)
    shard.add(random_columns(np.random.default_rng(5), OBS, ACT, 5), stamps=episode_stamps(1, 1, 0, 5))
    assert shard.stamps is None and "stamps" not in shard.sample_packed(4)[1]


# ---- the wire ----------------------------------------------------------------------------------------
def test_stamps_cross_the_wire_and_leave_unstamped_bytes_as_they_were() -> None:
    cols = random_columns(np.random.default_rng(6), OBS, ACT, 5)
    args = dict(sender="a.w0", incarnation="0" * 16, seq=3, worker=0, policy_version=1, columns=cols)
    plain = ExperienceFragment(**args)
    assert plain.encode() == encode_fragment("a.w0", "0" * 16, 3, 0, 1, cols)
    assert decode_fragment(plain.encode(), SPEC)[4] is None
    stamps = episode_stamps(9, 2, 10, 5)
    stamped = ExperienceFragment(**args, stamps=stamps).encode()
    sender, _, seq, rows, got = decode_fragment(stamped, SPEC)
    np.testing.assert_array_equal(got, stamps)
    np.testing.assert_array_equal(rows, pack_columns(cols).block)
    batch = dict(shard_id=0, indices=np.arange(5), uids=np.arange(5), weights=np.ones(5, np.float32),
                 source=np.zeros(5, np.uint8), columns=cols)  # fmt: skip
    assert decode_sample_reply(SampleBatch(**batch).encode(), SPEC).stamps is None
    back = decode_sample_reply(SampleBatch.trusted(stamps=stamps, **batch).encode(), SPEC)
    np.testing.assert_array_equal(back.stamps, stamps)
    assert {k for k in COLUMNS} <= set(back.columns)


@pytest.mark.parametrize(
    "stamps",
    [np.zeros((4, 3), np.int64), np.zeros((5, 2), np.int64), np.zeros((5, 3), np.float64),
     np.array([[1, -2, 3]] * 5, np.int64)],
    ids=["rows", "width", "dtype", "negative"],
)  # fmt: skip
def test_bad_stamps_are_refused_naming_the_field(stamps: np.ndarray) -> None:
    cols = random_columns(np.random.default_rng(7), OBS, ACT, 5)
    msg = ExperienceFragment(sender="a", incarnation="0" * 16, seq=1, worker=0, policy_version=0,
                             columns=cols, stamps=stamps)  # fmt: skip
    with pytest.raises(WireError, match="experience.stamps"):
        decode_message(msg.encode(), (ExperienceFragment,), SPEC)
    ok = no_stamps(5)
    good = msg.model_copy(update={"stamps": ok})
    assert decode_message(good.encode(), (ExperienceFragment,), SPEC).stamps.shape == (5, 3)

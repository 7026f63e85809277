"""Wire codec speed: our column encoding of a 512-transition batch against one map per transition
(FACTS.md: the way not to do it), encode + decode-with-validation, in the same run."""

from __future__ import annotations

import msgpack
import numpy as np
from timing import median_rate

from shared.messages import ExperienceFragment, RunSpec, decode_message
from shared.transitions import empty_columns

ROWS = 512


def main() -> None:
    rng = np.random.default_rng(0)
    cols = empty_columns(13, 6, ROWS)
    for k in cols:
        cols[k][:] = rng.standard_normal(cols[k].shape)
    spec = RunSpec(13, 6, max_fragment_rows=ROWS)
    msg = ExperienceFragment(
        sender="bench", incarnation="0" * 16, seq=1, worker=0, policy_version=0, columns=cols
    )

    def ours() -> None:
        decode_message(msg.encode(), (ExperienceFragment,), spec)

    rows = [{k: v[i].tolist() for k, v in cols.items()} for i in range(ROWS)]

    def per_transition() -> None:
        out = msgpack.unpackb(msgpack.packb(rows))
        {k: np.asarray([r[k] for r in out], np.float32) for k in cols}

    a, b = median_rate(ours, 200), median_rate(per_transition, 20)
    print(f"bench wire_batch512_roundtrip: ours={a:.0f} baseline={b:.0f} ratio={a / b:.1f} unit=batches/s")


if __name__ == "__main__":
    main()

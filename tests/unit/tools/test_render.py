"""`der render`: GIF and PNG output from the scripted demonstrator, a demo file and a checkpoint."""

from __future__ import annotations

import pytest
import torch
from PIL import Image

from der.cli import main
from services.learner.algorithms.ddpg import DDPG
from shared.normalize import RunningMeanStd
from tests.support.paths import REPO as ROOT

pytestmark = pytest.mark.unit

SMALL = ["--size", "64x48", "--max-frames", "6", "--every", "5"]


def test_gif_of_the_scripted_demonstrator(tmp_path, capsys):
    out = tmp_path / "peg.gif"
    assert main(["render", "--task", "peg-in-hole", "--out", str(out), *SMALL]) == 0
    with Image.open(out) as im:
        assert im.format == "GIF" and im.size == (64, 48) and im.n_frames == 6
    assert "scripted demonstrator" in capsys.readouterr().out


def test_png_of_a_demo_shows_first_and_last_frame(tmp_path, capsys):
    out = tmp_path / "lap.png"
    demo = ROOT / "demos" / "lap-joint" / "lap-joint-fast-00.npz"
    assert main(["render", "--demo", str(demo), "--out", str(out), "--size", "64x48", "--every", "50"]) == 0
    with Image.open(out) as im:
        assert im.size == (128, 48)
    assert "success" in capsys.readouterr().out


def test_policy_from_a_checkpoint(tmp_path):
    ckpt = tmp_path / "final.pt"
    torch.save({"ddpg": DDPG(13, 6).state_dict(), "normalizer": RunningMeanStd(13).to_dict()}, ckpt)
    out = tmp_path / "policy.gif"
    assert main(["render", "--task", "lap-joint", "--policy", str(ckpt), "--out", str(out), *SMALL]) == 0
    assert out.stat().st_size > 0
    # Wrong dims: a checkpoint of another env is refused with a message.
    torch.save({"ddpg": DDPG(3, 1).state_dict(), "normalizer": RunningMeanStd(3).to_dict()}, ckpt)
    with pytest.raises(SystemExit, match="obs/act dims 3/1"):
        main(["render", "--task", "lap-joint", "--policy", str(ckpt), "--out", str(out), *SMALL])
    ckpt.write_bytes(b"not a checkpoint")
    with pytest.raises(SystemExit, match="not a der learner checkpoint"):
        main(["render", "--task", "lap-joint", "--policy", str(ckpt), "--out", str(out), *SMALL])


def test_bad_requests_exit_2(tmp_path, capsys):
    assert main(["render", "--task", "peg-in-hole", "--out", str(tmp_path / "x.mp4")]) == 2
    assert main(["render", "--out", str(tmp_path / "x.gif")]) == 2
    demo = ROOT / "demos" / "lap-joint" / "lap-joint-fast-00.npz"
    assert (
        main(["render", "--task", "peg-in-hole", "--demo", str(demo), "--out", str(tmp_path / "x.gif")]) == 2
    )
    assert "is a demo of der/LapJoint-v0" in capsys.readouterr().err

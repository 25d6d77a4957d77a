"""tools/reverse_bvh.py: a BVH played backwards loads as the motion reversed (what
``--time-reverse`` trains on), and a bad file is named and skipped."""

from __future__ import annotations

import pytest
import torch
from tests.bvh_factory import make_bvh
from tests.tool_module import load_tool

from diffcap.io.bvh import write_bvh
from diffcap.io.bvh_motion import load_bvh


@pytest.fixture(scope="module")
def tool():
    return load_tool("reverse_bvh")


def test_a_reversed_file_loads_as_the_motion_reversed(tmp_path, tool, capsys):
    src, dst = tmp_path / "src", tmp_path / "dst"
    src.mkdir()
    write_bvh(make_bvh(frames=50, seed=3), src / "walk.bvh")
    (src / "broken.bvh").write_text("HIERARCHY\nROOT Hips\n")  # no MOTION section
    assert tool.main([str(src), str(dst)]) == 1  # one file skipped
    err = capsys.readouterr().err
    assert "broken.bvh" in err and "MOTION" in err
    assert sorted(p.name for p in dst.iterdir()) == ["walk_reversed.bvh"]  # nothing half-written
    fwd = load_bvh(src / "walk.bvh", fps=30.0)
    back = load_bvh(dst / "walk_reversed.bvh", fps=30.0)
    assert back.local_rot.shape == fwd.local_rot.shape
    # the file's frame time is 1/30 s written to 7 digits: both are resampled a hair (float32)
    torch.testing.assert_close(back.local_rot, fwd.reversed().local_rot, atol=2e-4, rtol=0)
    torch.testing.assert_close(back.trans, fwd.trans.flip(0), atol=1e-4, rtol=0)  # metres, world: 0.1 mm
    assert float((fwd.local_rot - fwd.local_rot.flip(0)).abs().max()) > 0.1  # not a still pose


def test_a_frame_count_that_does_not_match_is_an_error(tool):
    with pytest.raises(ValueError, match="x.bvh: 'Frames: 3' but 2 frame lines"):
        tool.reversed_bvh("HIERARCHY\nMOTION\nFrames: 3\nFrame Time: 0.1\n0 0\n0 0\n", "x.bvh")

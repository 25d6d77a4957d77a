"""tools/similar_motion.py: a motion class's frame-weighted error per source, against the first."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parents[1] / "tools" / "similar_motion.py"


@pytest.fixture(scope="module")
def tool():
    spec = importlib.util.spec_from_file_location("similar_motion", TOOL)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _eval(path: Path, clips: list[tuple[str, float, int]]) -> str:
    seqs = [{"name": n, "mpjpe_mm": e, "frames": f, "joint_mpjpe_mm": {"left_knee": e, "head": e / 2}}
            for n, e, f in clips]
    path.write_text(json.dumps({"per_sequence": seqs}))
    return str(path)


def test_frame_weighted_class_errors_and_their_ratio_to_the_reference(tmp_path, tool, capsys):
    ref = _eval(tmp_path / "a.json", [("dataset-1_walk_x", 30.0, 100), ("dataset-1_walk-back_y", 60.0, 50),
                                      ("dataset-1_bow_z", 90.0, 100)])
    other = _eval(tmp_path / "b.json", [("Female1_B14_WalkTurnRight135", 44.0, 10),
                                        ("Female1_D6_CartWheel", 1.0, 9)])
    assert tool.main([f"ref={ref}", f"new={other}", "--joints"]) == 0
    out = capsys.readouterr().out
    assert "| walk | 40.0 (2 clips) | 44.0 (1 clips, +10%) |" in out  # (30*100 + 60*50) / 150
    assert "| run | - | - |" in out
    assert "walk, new: left_knee 44, head 22" in out


def test_a_file_that_is_no_eval_output_is_named(tmp_path, tool, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    assert tool.main([f"x={bad}"]) == 2
    assert str(bad) in capsys.readouterr().err

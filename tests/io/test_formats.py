"""The format registry: one list of formats, folder listing by suffix, stems of multi-motion files."""

from __future__ import annotations

import pytest

from bvh_factory import make_bvh
from diffcap.errors import InputError
from diffcap.io.bvh import write_bvh
from diffcap.io.formats import FORMATS, REGISTRY, list_sources, load_sequences, motion_format


def test_formats_are_the_registry_in_command_line_order():
    assert FORMATS == ("bvh", "amass", "aistpp", "3dpw", "totalcapture") == tuple(REGISTRY)
    with pytest.raises(ValueError, match="unknown motion format 'fbx'"):
        motion_format("fbx")


def test_list_sources_by_suffix_recursively(tmp_path):
    (tmp_path / "a" / "b").mkdir(parents=True)
    for name in ("a/b/z.bvh", "a/y.BVH", "x.bvh", "notes.txt"):
        (tmp_path / name).write_text("")
    assert [p.relative_to(tmp_path).as_posix() for p in list_sources(tmp_path, "bvh")] == [
        "a/b/z.bvh", "a/y.BVH", "x.bvh",
    ]  # fmt: skip
    assert list_sources(tmp_path / "notes.txt", "bvh") == [tmp_path / "notes.txt"]  # a file is itself
    with pytest.raises(InputError, match="no such file"):
        list_sources(tmp_path / "nowhere", "bvh")


def test_load_sequences_names_a_single_motion_by_its_file(tmp_path):
    write_bvh(make_bvh(frames=10, seed=1), tmp_path / "take.bvh")
    ((stem, motion),) = load_sequences(tmp_path / "take.bvh", "bvh")
    assert stem == "take" and motion.fps == 60.0

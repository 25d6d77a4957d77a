"""Hostile SMPL files: a chumpy object that contains itself and a sparse matrix that claims
10^6 x 10^6 entries are one InputError naming the file, with no recursion and no allocation."""

import pickle
import sys
import types

import numpy as np
import pytest

from diffcap.body.smpl import SmplModel
from diffcap.errors import InputError


def _dump_with_fake_class(path, module: str, name: str, make, monkeypatch) -> None:
    """Pickle ``make(cls)`` where ``cls`` is a throwaway class importable as ``module.name``
    only while dumping: the file names the real class and the loader never has it."""
    cls = type(name, (), {})
    cls.__module__, cls.__qualname__ = module, name
    parts = module.split(".")
    for i in range(1, len(parts) + 1):
        monkeypatch.setitem(sys.modules, ".".join(parts[:i]), types.ModuleType(".".join(parts[:i])))
    setattr(sys.modules[module], name, cls)
    with open(path, "wb") as f:
        pickle.dump(make(cls), f, protocol=2)
    monkeypatch.undo()


def test_a_chumpy_object_that_contains_itself_is_refused(tmp_path, monkeypatch):
    def make(cls):
        ch = cls()
        ch.__dict__["x"] = ch  # a cycle: its value is itself
        return {k: ch for k in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights",
                                "kintree_table", "f")}

    path = tmp_path / "cycle.pkl"
    _dump_with_fake_class(path, "chumpy.ch", "Ch", make, monkeypatch)
    with pytest.raises(InputError, match=r"cycle\.pkl: .*nested more than 8 deep"):
        SmplModel.load(path)


def test_a_sparse_matrix_claiming_a_trillion_entries_is_refused(tmp_path, monkeypatch):
    def make(cls):
        m = cls()
        m.__dict__.update(_shape=(10**6, 10**6), data=np.ones(1), indices=np.zeros(1, np.int32),
                          indptr=np.zeros(10**6 + 1, np.int32))
        plain = {k: np.zeros(1) for k in ("shapedirs", "posedirs", "weights", "kintree_table", "f")}
        return {"J_regressor": m, **plain, "v_template": np.zeros((10, 3))}

    path = tmp_path / "huge.pkl"
    _dump_with_fake_class(path, "scipy.sparse._csr", "csr_matrix", make, monkeypatch)
    with pytest.raises(InputError, match=r"huge\.pkl: .*claims 1000000 x 1000000"):
        SmplModel.load(path)

"""The controller's cache of knowledge bases (review of issue 37, finding 13): a data_dir is
checked (it has trajectories, and not more than controller.max_trajectories) before any cached
knowledge is evicted for it, so alternating bad and good requests reload nothing, and a
directory holding every split is refused rather than loaded past the memory limit. The
servicer's cache with load_split counted, not run (a real split is 450 MB and minutes)."""

from __future__ import annotations

import logging
from types import SimpleNamespace

import pytest

from htnlift.common.config import Config
from htnlift.controller import service


def _split(root, n: int):
    for i in range(n):
        d = root / f"task{i}" / "trial"
        d.mkdir(parents=True)
        (d / "traj_data.json").write_text("{}")
    return root


@pytest.fixture
def servicer(monkeypatch):
    loads = []

    def load_split(data_dir, alfred_root, cache_dir):
        loads.append(str(data_dir))
        return None, f"kb of {data_dir}"

    monkeypatch.setattr(service, "load_split", load_split)
    config = Config()
    config.controller.max_knowledge_bases = 2
    config.controller.max_trajectories = 3
    s = service.ControllerServicer.__new__(service.ControllerServicer)
    s.ctx = SimpleNamespace(config=config, log=logging.getLogger("test"))
    s._kbs = {}
    return s, loads


def test_a_bad_data_dir_evicts_no_loaded_knowledge(tmp_path, servicer):
    s, loads = servicer
    a, b = _split(tmp_path / "a", 2), _split(tmp_path / "b", 1)
    (tmp_path / "empty").mkdir()
    big = _split(tmp_path / "all", 4)  # more than max_trajectories: every split at once
    assert s._knowledge(str(a), None) == f"kb of {a}" and s._knowledge(str(b), None) == f"kb of {b}"
    for _ in range(3):  # bad requests between good ones
        with pytest.raises(FileNotFoundError, match="no traj_data.json"):
            s._knowledge(str(tmp_path / "empty"), None)
        with pytest.raises(ValueError, match="too_large: 4 trajectories"):
            s._knowledge(str(big), None)
        with pytest.raises(FileNotFoundError):
            s._knowledge(str(tmp_path / "missing"), None)
        assert s._knowledge(str(a), None) == f"kb of {a}" and s._knowledge(str(b), None) == f"kb of {b}"
    assert loads == [str(a), str(b)]  # each loaded once: nothing was evicted by the bad ones
    c = _split(tmp_path / "c", 1)
    s._knowledge(str(c), None)  # a third good one: the least recently used (a) goes
    assert list(s._kbs) == [str(b), str(c)]

"""The digest of the code that makes an artifact: every module it may import, the ones imported
inside functions too, and the libraries' versions; and the tests' models kept between clones
under it (tests/warm.py)."""

from __future__ import annotations

import os

from htnlift.common.alfred.training import TrainingSplit, floor_plans_to_hold_out
from htnlift.common.source_digest import import_closure, source_digest
from htnlift.llm.learned import build_key, load_learned_parser

from .alfred import ALFRED_ROOT, needs_alfred
from .helpers import PROJECT_CACHE
from .warm import HOLDOUT, KEPT, keep_models, restore_models


def _package(root, files: dict[str, str]):
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)


def test_the_closure_follows_every_import_and_nothing_else(tmp_path):
    _package(
        tmp_path,
        {
            "__init__.py": "",
            "a/__init__.py": "",
            "a/top.py": "from . import near\nimport json\n\ndef later():\n    from ..b.far import thing\n",
            "a/near.py": "from htnlift.c import absolute\n",
            "b/__init__.py": "",
            "b/far.py": "thing = 1\n",
            "c/__init__.py": "",
            "c/absolute.py": "",
            "d/unused.py": "from ..a import top\n",
        },
    )
    names = {p.relative_to(tmp_path).as_posix() for p in import_closure("htnlift.a.top", tmp_path)}
    assert names == {
        "__init__.py",
        "a/__init__.py",
        "a/top.py",
        "a/near.py",
        "b/__init__.py",
        "b/far.py",
        "c/__init__.py",
        "c/absolute.py",
    }


def test_the_parsers_code_is_its_own_closure_and_the_digest_names_the_libraries():
    names = {p.name for p in import_closure("htnlift.llm.learned")}
    assert {"learned.py", "goal_encoder.py", "parser_model.py", "parser_store.py", "records.py"} <= names
    assert not names & {"planner.py", "pipeline.py", "episode.py", "config.py"}
    plain = source_digest("htnlift.llm.learned")
    assert source_digest("htnlift.llm.learned", ("torch",)) != plain
    assert source_digest("htnlift.llm.learned", ("no-such-distribution",)) != plain


@needs_alfred
def test_a_kept_parser_is_taken_by_a_fresh_cache_and_only_the_newest_are_kept(tmp_path):
    pattern = f"parser-*-{build_key(ALFRED_ROOT)}"
    split = TrainingSplit.of(ALFRED_ROOT, floor_plans_to_hold_out(TrainingSplit.of(ALFRED_ROOT).directory, *HOLDOUT))
    trained = load_learned_parser(split, PROJECT_CACHE)  # tests/warm.py trained it
    kept, fresh = tmp_path / "kept", tmp_path / "fresh"
    keep_models(PROJECT_CACHE, kept, pattern)
    restored = restore_models(kept, fresh, pattern)
    mine = next(name for name in restored if name.startswith(f"parser-{split.key()}-"))
    before = os.stat(fresh / mine / "model.json").st_ino
    assert load_learned_parser(split, fresh).data_hash == trained.data_hash
    assert os.stat(fresh / mine / "model.json").st_ino == before, "the kept parser was trained again"
    # a parser other code would train is not restored; the newest KEPT stay
    assert restore_models(kept, tmp_path / "other", "parser-*-0000000000") == []
    for i in range(KEPT + 2):
        (tmp_path / "many" / f"parser-{i}-x").mkdir(parents=True)
        (tmp_path / "many" / f"parser-{i}-x" / "model.json").write_text(str(i))
    keep_models(tmp_path / "many", kept, "parser-*-x")
    left = {p.name for p in kept.glob("parser-*")}  # the real parsers were kept before them: older
    assert len(left) == KEPT and left <= {f"parser-{i}-x" for i in range(KEPT + 2)}

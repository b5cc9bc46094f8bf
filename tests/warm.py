"""Train what many tests share into the project cache before they start: `make test` runs this,
then pytest on both cores. Without it the two pytest-xdist workers would each train the same
parser at their first episode; with it, what the suite trains (the parser on the whole train
split, and everything for the tests' floor-plan holdout) runs side by side here, a process each,
and every test loads it.

    python -m tests.warm        (what is cached already is loaded, not trained again)

The trained parsers and method encoders, the costliest of these (minutes on two cores), are also
kept outside the checkout, in $KEPT_MODELS_DIR (default ~/.cache/htnlift/kept-models; "off" keeps
none), as PANDA's build is: their cache keys name their data, their seed and a digest of the code
and libraries that train them (`build_key` in llm/learned.py and learner/contrastive.py), so a
fresh clone takes only the models its own code would train. The newest KEPT of each kind stay."""

from __future__ import annotations

import os
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

# The tests' floor-plan holdout: 100 of train's 108 floor plans held out, so what is learned without
# them trains on the other 8 in seconds; what the holdout tests prove does not depend on its size
# (docs/eval-holdout holds out 10).
HOLDOUT = (100, 0)


def whole_train_split() -> str:
    from htnlift.common.config import load_config
    from htnlift.controller.policy.search import load_search_prior

    from .alfred import knowledge
    from .helpers import PROJECT_CACHE, ensure_trained_parser, learned_domains

    start = time.time()
    ensure_trained_parser()
    load_search_prior(load_config(None, env={}).training_split, PROJECT_CACHE)
    learned_domains()
    knowledge()
    return f"parser, search prior, domains and valid_seen's knowledge: {time.time() - start:.0f} s"


def floor_plan_holdout() -> str:
    from htnlift.common.config import load_config
    from htnlift.evaluation.episode_tools import prepare_holdout

    from .helpers import PROJECT_CACHE

    start = time.time()
    config = load_config(None, env={})
    config.cache_dir = str(PROJECT_CACHE)
    prepare_holdout(config, *HOLDOUT)
    return f"the floor-plan holdout's parser, search prior and domains: {time.time() - start:.0f} s"


KEPT = 4


def kept_models() -> Path | None:
    where = os.environ.get("KEPT_MODELS_DIR", "")
    if where == "off":
        return None
    return Path(where) if where else Path.home() / ".cache" / "htnlift" / "kept-models"


def this_codes_models() -> tuple[str, ...]:
    """Glob patterns of the cached models this checkout's code would train."""
    from htnlift.learner.contrastive import build_key as encoder_build
    from htnlift.llm.learned import build_key as parser_build

    from .alfred import ALFRED_ROOT

    return (f"parser-*-{parser_build(ALFRED_ROOT)}", f"method-encoder-*-{encoder_build()}")


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)  # a model's files are replaced whole, never written in place
    except OSError:
        shutil.copy2(src, dst)


def _place(src: Path, dst: Path) -> None:
    """A model's directory copied whole under a temporary name, then renamed into place."""
    tmp = dst.with_name(f".{dst.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp, copy_function=_link_or_copy)
    shutil.rmtree(dst, ignore_errors=True)
    os.replace(tmp, dst)


def _models(cache: Path, pattern: str) -> list[Path]:
    return sorted(p for p in cache.glob(pattern) if p.is_dir())


def restore_models(kept: Path, cache: Path, pattern: str) -> list[str]:
    """This code's kept models, into the project cache (a damaged parser is found out and trained
    again by load_learned_parser, which checks every file's hash)."""
    restored = []
    for src in _models(kept, pattern):
        if not (cache / src.name).exists():
            _place(src, cache / src.name)
            restored.append(src.name)
        src.touch()
    return restored


def _same(a: Path, b: Path) -> bool:
    files = sorted(p.name for p in a.iterdir())
    return (
        b.is_dir()
        and files == sorted(p.name for p in b.iterdir())
        and all((a / f).read_bytes() == (b / f).read_bytes() for f in files if f.endswith(".json"))
    )


def keep_models(cache: Path, kept: Path, pattern: str) -> None:
    """The models this code trained or took, kept (replacing a kept copy that differs); then only
    the newest KEPT of their kind (the pattern's first word)."""
    kept.mkdir(parents=True, exist_ok=True)
    for src in _models(cache, pattern):
        dst = kept / src.name
        if not _same(src, dst):
            _place(src, dst)
        dst.touch()
    kind = pattern.split("*")[0]
    for old in sorted(kept.glob(f"{kind}*"), key=lambda p: p.stat().st_mtime, reverse=True)[KEPT:]:
        shutil.rmtree(old, ignore_errors=True)


def main() -> int:
    from .helpers import PROJECT_CACHE

    kept, patterns = kept_models(), this_codes_models()
    if kept is not None:
        PROJECT_CACHE.mkdir(parents=True, exist_ok=True)
        for pattern in patterns:
            for name in restore_models(kept, PROJECT_CACHE, pattern):
                print(f"tests.warm: {name} from {kept}", flush=True)
    with ProcessPoolExecutor(2) as pool:
        jobs = [pool.submit(whole_train_split), pool.submit(floor_plan_holdout)]
        for job in jobs:
            print(f"tests.warm: {job.result()}", flush=True)
    if kept is not None:
        for pattern in patterns:
            keep_models(PROJECT_CACHE, kept, pattern)
    return 0


if __name__ == "__main__":
    sys.exit(main())

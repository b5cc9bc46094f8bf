"""Train what many tests share into the project cache before they start: `make test` runs this,
then pytest on both cores. Without it the two pytest-xdist workers would each train the same
parser at their first episode; with it, what the suite trains (the parser on the whole train
split, and everything for the tests' floor-plan holdout) runs side by side here, a process each,
and every test loads it.

    python -m tests.warm        (what is cached already is loaded, not trained again)"""

from __future__ import annotations

import sys
import time
from concurrent.futures import ProcessPoolExecutor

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


def main() -> int:
    with ProcessPoolExecutor(2) as pool:
        jobs = [pool.submit(whole_train_split), pool.submit(floor_plan_holdout)]
        for job in jobs:
            print(f"tests.warm: {job.result()}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

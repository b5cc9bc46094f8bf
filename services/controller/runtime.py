"""The two ways an episode reaches language, vision and planning: in-process engines (the
default of every tool), or the running services (gRPC for requests, camera frames over Zenoh
to the vision service). Both build the same `Runtime` for the same EpisodeRunner."""

from __future__ import annotations

from pathlib import Path

from ..common.alfred import load_ontology
from ..llm.client import RemoteLanguage, local_language
from ..planner.client import RemotePlanner, local_planner
from ..vision.client import RemoteMap, local_map
from .episode import Runtime
from .policy.search import load_search_prior

# maps whose reset did not reach vision (a link cut), freed before the next episode: the oldest
# past this many are left to idle out
MAX_UNFREED_MAPS = 8
# and tried this long each then: a link just back takes a reconnect (up to 2 s of backoff) before
# a call gets through, and nobody waits on a report
UNFREED_RETRY_S = 5.0


class LocalStack:
    """In-process language engine, planner and maps."""

    def __init__(self, config, domains: Path | None = None) -> None:
        if domains is not None:
            config.planner.domains = str(Path(domains).resolve())
        self.config = config
        self.ontology = load_ontology(config.alfred_path)
        self.classes = sorted(self.ontology.world_classes)
        self.language = local_language(config)
        self.planner = local_planner(config, strict=True)
        self.prior = load_search_prior(config.training_split, config.cache_path)

    def make_runtime(self, agent, episode_id: str) -> Runtime:
        start = agent.last.pose
        feed = local_map(
            self.classes,
            (start.x, start.z),
            receptacles=self.ontology.receptacles,
            placeable=self.ontology.pickupable | self.ontology.movable_receptacles,
        )
        return Runtime(
            self.language,
            feed,
            self.planner,
            self.prior,
            self.ontology.openable,
            self.ontology.pickupable,
            self.config.planner.timeout_s,
        )

    def close(self) -> None:
        self.planner.close()


class RemoteStack:
    """Clients of the running llm, vision and planner services, and the bus."""

    def __init__(self, config, bus) -> None:
        self.config, self.bus = config, bus
        self.ontology = load_ontology(config.alfred_path)
        self.language = RemoteLanguage(config.llm.target, retry_s=config.llm.retry_s)
        self.planner = RemotePlanner(config.planner.target, retry_s=config.planner.retry_s)
        self.prior = load_search_prior(config.training_split, config.cache_path)
        self.maps: list[RemoteMap] = []
        self.unfreed: list[RemoteMap] = []  # reset tried and not reached: tried again, bounded

    def make_runtime(self, agent, episode_id: str) -> Runtime:
        start = agent.last.pose
        # an episode cut off with its map still in vision: that map still counts as the robot's,
        # in use, and two such refused the next episode's frames (robot_busy) until they idled out
        self._free_unfreed()
        view = RemoteMap(
            self.bus,
            self.config.vision.target_for(self.config.robot),  # its robot's shard
            self.config.robot,
            episode_id,
            (start.x, start.z),
            retry_s=self.config.vision.retry_s,
        )
        view.begin((start.x, start.z))  # the map made by this authorised call, not by a bus frame
        self.maps.append(view)
        return Runtime(
            self.language,
            view,
            self.planner,
            self.prior,
            self.ontology.openable,
            self.ontology.pickupable,
            self.config.planner.timeout_s,
        )

    def _free_unfreed(self) -> None:
        while self.unfreed and self.unfreed[0].reset(UNFREED_RETRY_S):  # one not reached: nor the rest
            self.unfreed.pop(0)

    def release(self) -> None:
        self.unfreed += [m for m in self.maps if not m.free()]
        del self.unfreed[:-MAX_UNFREED_MAPS]
        self.maps.clear()

    def close(self) -> None:
        self.release()
        self._free_unfreed()
        self.planner.close()

"""The planner service as its own process: each outcome, hard timeouts, deadlines, the bounded
pool, metrics, and new domains announced on the bus."""

from __future__ import annotations

import hashlib
import re
import threading
import time
import urllib.request

import grpc
import pytest

from htnlift.common.alfred import load_ontology
from htnlift.common.bus import DOMAINS_KEY, Bus
from htnlift.common.goal import FormalGoal
from htnlift.common.messages import DomainVersionAnnounced
from htnlift.common.pb import planner_pb2, planner_pb2_grpc
from htnlift.planner.domains import DomainRegistry
from htnlift.sim.oracle import Oracle

from .alfred import ALFRED_ROOT, first_of, needs_alfred, world_of
from .helpers import spawn, stop, wait_serving, wait_until, write_stack_config
from .planner_domains import write_store_version

pytestmark = needs_alfred
ONT = load_ontology(ALFRED_ROOT)


@pytest.fixture
def planner(tmp_path):
    store = tmp_path / "domains"
    write_store_version(store, ONT, hard=True, broken=True)  # v0001
    # Aries by default here: these tests are about killing a search in its own process group
    path, cfg = write_stack_config(
        tmp_path, planner={"domains": str(store), "max_concurrent": 2, "timeout_s": 5, "backend": "aries"}
    )
    router = spawn(["router"], path, log=tmp_path / "router.log")
    proc = spawn(["serve", "planner"], path, log=tmp_path / "planner.log")
    try:
        wait_serving(cfg.planner.target, proc, timeout_s=60)
        with grpc.insecure_channel(cfg.planner.target) as ch:
            yield planner_pb2_grpc.PlannerStub(ch), cfg, store, path
    finally:
        stop(proc)
        stop(router)


def _request(task_type="pick_and_place_simple", timeout_s=5.0, edit=None):
    traj = first_of(task_type, lambda t: not t.pddl_params.object_sliced)
    w = world_of(traj)
    scene = Oracle(w, FormalGoal.from_trajectory(traj)).scene_description().to_proto()  # the wire form, to edit
    goal = FormalGoal.from_trajectory(traj).to_proto()
    if edit:
        edit(goal, scene)
    return planner_pb2.PlanRequest(goal=goal, scene=scene, timeout_s=timeout_s)


def _metrics(cfg) -> str:
    return urllib.request.urlopen(f"http://127.0.0.1:{cfg.planner.metrics_port}/metrics", timeout=5).read().decode()


def test_each_outcome(planner):
    stub, cfg, _store, _ = planner
    ok = stub.Plan(_request(), timeout=30)
    assert ok.outcome == planner_pb2.PLAN and ok.domain == "pick_and_place_simple" and ok.domain_version == "v0001"
    actions = [s.action for s in ok.steps]
    assert actions[0] == "GotoLocation" and "PickupObject" in actions and actions[-1] == "PutObject"
    inproc = stub.Plan(
        planner_pb2.PlanRequest(goal=_request().goal, scene=_request().scene, backend="inprocess"), timeout=30
    )
    assert inproc.outcome == planner_pb2.PLAN and inproc.backend == "inprocess"
    assert [s.action for s in inproc.steps] == actions  # the two backends agree on this problem
    ids = {o.id for o in _request().scene.objects}
    assert all(a in ids for s in ok.steps for a in s.args if a)  # steps act on scene ids
    assert ok.tree[0].task == "root" and ok.tree[ok.tree[0].children[0]].task == "solve"

    def drop_parent(goal, scene):
        goal.parent = "Bathtub"

    no = stub.Plan(_request(edit=drop_parent), timeout=30)
    assert no.outcome == planner_pb2.UNSOLVABLE and "Bathtub" in no.reason

    def no_microwave(goal, scene):
        keep = [o for o in scene.objects if o.object_class != "Microwave"]
        del scene.objects[:]
        scene.objects.extend(keep)

    search_no = stub.Plan(_request("pick_heat_then_place_in_recep", edit=no_microwave), timeout=30)
    assert search_no.outcome == planner_pb2.UNSOLVABLE and search_no.reason.startswith("Aries")

    broken = stub.Plan(_request("pick_clean_then_place_in_recep"), timeout=30)
    assert broken.outcome == planner_pb2.ERROR and "does not parse" in broken.reason
    missing = stub.Plan(_request("look_at_obj_in_light"), timeout=30)
    assert missing.outcome == planner_pb2.ERROR and "no domain" in missing.reason
    with pytest.raises(grpc.RpcError) as err:
        stub.Plan(planner_pb2.PlanRequest(), timeout=10)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT


def test_domains_are_parsed_when_first_asked_for_and_by_the_service_at_its_start(planner, tmp_path):
    _, _, store, _ = planner
    reg = DomainRegistry(ONT)
    version = reg.load(store)
    # nothing parsed yet: the broken domain is not known broken, every file is named
    assert reg.errors == {} and len(reg.names()) == sum(len(version.domain_files(t)) for t in version.task_types)
    assert reg.for_task("pick_clean_then_place_in_recep") == []
    assert "does not parse" in reg.errors["pick_clean_then_place_in_recep"]
    assert [d.info.task_type for d in reg.for_task("pick_and_place_simple")] == ["pick_and_place_simple"]
    assert reg.check() == reg.errors and "pick_clean_then_place_in_recep" not in " ".join(reg.names())
    # the service parsed every domain before it served: the broken one is in its log
    log = tmp_path / "planner.log"
    wait_until(lambda: "domain not loaded" in log.read_text(), 30, "the service's start-up check of its domains")


def test_timeout_kills_the_search_and_others_are_served(planner):
    stub, cfg, _store, _ = planner
    # Ordering, not wall-clock bounds on the easy answer: on a loaded two-core CI machine a
    # plan that takes 0.3 s alone took 1.3 s beside the hard search.
    hard_timeout_s = 4.0
    hard = _request("pick_cool_then_place_in_recep", timeout_s=hard_timeout_s)
    results = {}
    t = threading.Thread(target=lambda: results.setdefault("hard", stub.Plan(hard, timeout=30)))
    start = time.time()
    t.start()
    wait_until(lambda: "htnlift_planner_inflight 1.0" in _metrics(cfg), 5, "hard search running")
    easy = stub.Plan(_request(), timeout=30)
    assert easy.outcome == planner_pb2.PLAN
    assert t.is_alive(), "the easy request waited for the hard search to end"
    t.join(hard_timeout_s + 10)
    took = time.time() - start
    assert results["hard"].outcome == planner_pb2.TIMEOUT and "killed" in results["hard"].reason
    assert hard_timeout_s - 0.1 < took < hard_timeout_s + 3.0  # killed at its timeout, not left running
    text = _metrics(cfg)
    assert re.search(
        r'htnlift_planner_timeouts_total\{backend="aries",domain="pick_cool_then_place_in_recep"\} 1\.0', text
    )
    assert re.search(
        r'htnlift_planner_search_seconds_bucket\{backend="aries",domain="pick_and_place_simple",le="0\.5",outcome="PLAN"\}',
        text,
    )
    assert "htnlift_planner_inflight 0.0" in text and "htnlift_planner_overruns_total" in text


def test_grpc_deadline_and_cancellation_stop_the_search(planner):
    stub, cfg, _store, _ = planner
    start = time.time()
    try:  # the search is bounded by the caller's deadline: a TIMEOUT answer just inside it
        resp = stub.Plan(_request("pick_cool_then_place_in_recep", timeout_s=60), timeout=1.0)
        assert resp.outcome == planner_pb2.TIMEOUT
    except grpc.RpcError as err:
        assert err.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    assert time.time() - start < 3.0  # a 60 s search bounded by the 1 s deadline
    wait_until(lambda: "htnlift_planner_inflight 0.0" in _metrics(cfg), 3, "search stopped at the deadline")
    future = stub.Plan.future(_request("pick_cool_then_place_in_recep", timeout_s=60), timeout=60)
    wait_until(lambda: "htnlift_planner_inflight 1.0" in _metrics(cfg), 5, "search running")
    future.cancel()
    cancelled_at = time.time()
    wait_until(lambda: "htnlift_planner_inflight 0.0" in _metrics(cfg), 3, "search stopped on cancellation")
    assert time.time() - cancelled_at < 2


def test_full_pool_answers_resource_exhausted(planner):
    stub, cfg, _store, _ = planner
    hard = _request("pick_cool_then_place_in_recep", timeout_s=3)
    threads = [threading.Thread(target=lambda: stub.Plan(hard, timeout=30)) for _ in range(2)]
    for t in threads:
        t.start()
    wait_until(lambda: "htnlift_planner_inflight 2.0" in _metrics(cfg), 5, "two searches running")
    with pytest.raises(grpc.RpcError) as err:
        stub.Plan(_request(), timeout=10)
    assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    for t in threads:
        t.join(15)


def test_new_domains_announced_on_the_bus_are_loaded_and_spoofed_ones_are_not(planner, tmp_path, measured):
    """Any bus peer can announce: only a newer version inside the planner's own store, whose
    manifest matches the announced sha256 and whose files match the manifest, is loaded."""
    import shutil

    stub, cfg, store, _ = planner

    def version() -> str:
        return stub.ListDomains(planner_pb2.ListDomainsRequest(), timeout=5).version

    assert version() == "v0001"
    v1 = store / "versions" / "v0001"
    v1_sha = hashlib.sha256((v1 / "manifest.json").read_bytes()).hexdigest()
    v2 = write_store_version(store, ONT)  # no broken clean domain
    outside = tmp_path / "elsewhere" / "versions" / "v0009"
    shutil.copytree(v2.directory, outside)
    tampered = store / "versions" / "v0003"
    shutil.copytree(v2.directory, tampered)
    (tampered / "pick_and_place_simple.hddl").write_text("(define (domain evil))")
    tampered_sha = hashlib.sha256((tampered / "manifest.json").read_bytes()).hexdigest()
    spoofed = [
        DomainVersionAnnounced("v0009", str(outside), v2.manifest_sha256),  # outside the store
        DomainVersionAnnounced("v0002", str(v2.directory), "0" * 64),  # a wrong sha
        DomainVersionAnnounced("v0001", str(v1), v1_sha),  # not newer than what is loaded... after v2
        DomainVersionAnnounced("v0003", str(tampered), tampered_sha),  # a file that fails its hash
        DomainVersionAnnounced("v0002", str(store / "versions" / ".." / ".." / "elsewhere"), v2.manifest_sha256),
    ]
    with Bus(cfg.bus) as bus:
        time.sleep(0.5)  # the subscription reaches the router
        for msg in spoofed[:2]:
            bus.publish(DOMAINS_KEY, msg)

        def announced():
            bus.publish(DOMAINS_KEY, DomainVersionAnnounced("v0002", str(v2.directory), v2.manifest_sha256))
            return version() == "v0002"

        wait_until(announced, 20, "v0002 loaded", period_s=0.5)
        for msg in spoofed[2:]:
            bus.publish(DOMAINS_KEY, msg)
        time.sleep(1.5)
    assert version() == "v0002"
    refused = _metrics(cfg)
    assert 'htnlift_planner_announcements_total{outcome="refused"} 5.0' in refused, refused
    measured(
        "5 spoofed domain announcements (outside the store, wrong sha, older, tampered file, traversal)",
        "all 5 refused and counted; the honest v0002 loaded",
    )
    again = stub.Plan(_request("pick_clean_then_place_in_recep"), timeout=30)
    assert again.outcome == planner_pb2.ERROR and "no domain" in again.reason  # v0002 has no broken clean domain


def test_plan_eval_through_the_service_matches_in_process(planner, tmp_path):
    import shutil

    from htnlift.common.config import load_config
    from htnlift.evaluation.plans import plan_eval
    from htnlift.planner.client import RemotePlanner
    from htnlift.planner.engine import make_engine

    from .alfred import CACHE, valid_seen

    stub, cfg, store, path = planner
    data = tmp_path / "few"
    for i, traj in enumerate([t for t in valid_seen() if t.task_type == "pick_and_place_simple"][:4]):
        (data / f"e{i}").mkdir(parents=True)
        shutil.copy(traj.path, data / f"e{i}" / "traj_data.json")
    remote = RemotePlanner(cfg.planner.target)
    local_cfg = load_config(path, env={})
    local = make_engine(local_cfg, strict=True)
    try:
        a = plan_eval(remote, data, ALFRED_ROOT, CACHE, backend="aries", timeout_s=10, progress=False)
        b = plan_eval(local, data, ALFRED_ROOT, CACHE, backend="aries", timeout_s=10, progress=False)
    finally:
        remote.close()
        local.close()
    assert a["outcomes"] == b["outcomes"] == {"PLAN": 4} and a["success_rate"] == b["success_rate"]
    assert a["backend"] == "aries" and a["domains_version"] == "v0001"

"""Zenoh TLS + user/password + per-role ACL from ``launch.py router --secure``'s files, on a real router."""
from __future__ import annotations

import stat
import time

import pytest

from common.config import Config, ConfigError, save_resolved
from common.security import make_secure_dir
from common.transport import (Node, WeightsFollower, WeightsPublisher, alive_nodes, free_port, open_router,
                              wait_for)
from common.wire import PairOffer, PairRequest, Preference, Stats, WeightsPart, WeightsPartRequest
from tests import wire_samples

RUN = "sec"


@pytest.fixture(scope="module")
def secure(tmp_path_factory):
    """A secure dir and a TLS router using it (module-wide: certificates take a second to make)."""
    out = tmp_path_factory.mktemp("secure")
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router_json5 = make_secure_dir(out, RUN, [], [endpoint], ["alice", "mallory"])
    cfg = Config()
    cfg.run.name = RUN
    cfg.transport.zenoh_config = str(router_json5)
    router = open_router(cfg.transport, [endpoint])
    yield out, endpoint
    router.close()


def _cfg(secure, user: str | None, password_file: str | None = None, zenoh_config: str | None = None) -> Config:
    out, endpoint = secure
    cfg = Config()
    cfg.run.name = RUN
    cfg.transport.connect = [endpoint]
    cfg.transport.stats_every_s = 0.3
    cfg.transport.zenoh_config = str(out / f"{user or 'observer'}.json5") if zenoh_config is None else zenoh_config
    if user:
        cfg.transport.user = user
        cfg.transport.password_file = password_file or str(out / f"{user}.password")
    return cfg


@pytest.fixture
def nodes(secure):
    made = []

    def node(user: str, service: str, node_id: str, **kw) -> Node:
        made.append(Node(_cfg(secure, user, **kw), service, node_id, handle_signals=False))
        return made[-1]
    yield node
    for n in made:
        n.close()


def test_secrets_are_private_files(secure):
    out, _ = secure
    for name in ("ca.key", "router.key", "users.txt", "alice.password", "learner.password"):
        assert stat.S_IMODE((out / name).stat().st_mode) == 0o600, name
    assert stat.S_IMODE(out.stat().st_mode) == 0o700


def test_without_credentials_or_with_a_wrong_password_or_an_untrusted_ca_nobody_connects(secure, tmp_path):
    out, _ = secure
    (tmp_path / "wrong").write_text("not-the-password\n")
    (tmp_path / "plain.json5").write_text("{}")
    for cfg in (_cfg(secure, None), _cfg(secure, "alice", password_file=str(tmp_path / "wrong")),
                _cfg(secure, "alice", zenoh_config=str(tmp_path / "plain.json5"))):
        with pytest.raises(ConnectionError):
            Node(cfg, "label", "x", handle_signals=False)


def test_each_role_does_its_part_and_nothing_more(nodes):
    learner = nodes("learner", "learner", "learner")
    actor = nodes("actor", "actor", "actor-0")
    reward = nodes("reward", "reward", "reward-0")
    mallory = nodes("mallory", "label", "mallory")
    stats_seen = actor.subscribe(actor.keys.stats_of("learner"), Stats, when_full="drop_oldest")
    prefs_seen = reward.subscribe(reward.keys.prefs(), Preference, when_full="drop_oldest")

    WeightsPublisher(learner, "policy").publish(3, b"real weights")
    follower = WeightsFollower(actor, "policy")
    assert wait_for(lambda: follower.poll(force_query=True, timeout=2) is not None, 10)   # the learner serves
    assert follower.held_version == 3
    assert wait_for(lambda: stats_seen.get(timeout=0.1) is not None, 5)                   # its stats arrive

    WeightsPublisher(reward, "reward").publish(2, b"real reward weights")
    WeightsPublisher(mallory, "policy").publish(10 ** 15, b"forged weights")             # a labeller's try
    WeightsPublisher(mallory, "reward").publish(10 ** 15, b"forged reward weights")
    fake_actors = [mallory.session.liveliness().declare_token(mallory.keys.alive("actor", f"fake-{i}"))
                   for i in range(5)]
    request = WeightsPartRequest(kind="policy", version=0, offset=0)
    mallory_pub = mallory.publisher(mallory.keys.stats("learner", "learner"), reliable=True)
    prefs_pub = mallory.publisher(mallory.keys.prefs(), reliable=True)
    for _ in range(5):
        prefs_pub.put(wire_samples.preference())
        mallory_pub.put(Stats(service="learner", node_id="learner", counters={"env_steps": 1e9}))
        time.sleep(0.1)
    time.sleep(1.0)
    versions = [p.version for p in actor.query(actor.keys.weights_latest("policy"), request, WeightsPart,
                                               timeout=2, every_queryable=True)]
    assert versions == [3]                                       # nothing served by the labeller arrives
    reward_request = WeightsPartRequest(kind="reward", version=0, offset=0)
    assert [p.version for p in learner.query(learner.keys.weights_latest("reward"), reward_request, WeightsPart,
                                             timeout=2, every_queryable=True)] == [2]
    assert [k for k in alive_nodes(actor.session, actor.keys) if "fake" in k] == []   # no fake actors counted
    for token in fake_actors:
        token.undeclare()
    assert prefs_seen.get(timeout=0.5) is None
    forged = [m for _k, m in stats_seen.drain() if m.counters.get("env_steps") == 1e9]
    assert forged == []


def test_a_labeller_can_only_ask_on_its_own_keys(nodes):
    preference = nodes("preference", "preference", "preference-0")
    preference.serve(preference.keys.pairs_next_all(), PairRequest,
                     lambda req, key: PairOffer(status="none", message=key))
    alice = nodes("alice", "label", "alice")
    mallory = nodes("mallory", "label", "mallory")
    own = PairRequest(labeller="alice")
    assert wait_for(lambda: bool(alice.query(alice.keys.pairs_next("alice"), own, PairOffer, 1.0)), 10)
    assert mallory.query(mallory.keys.pairs_next("alice"), own, PairOffer, 1.0) == []   # ACL: not its key


def test_saved_configs_never_hold_the_password(tmp_path, monkeypatch):
    cfg = Config()
    cfg.transport.user, cfg.transport.password = "learner", "s3cret-pw"
    path = save_resolved(cfg, tmp_path, "learner")
    assert "s3cret-pw" not in path.read_text()
    monkeypatch.setenv("HPPG_ZENOH_PASSWORD", "from-env")
    assert cfg.transport.resolved_password() == "from-env"
    cfg.transport.password_file = str(tmp_path / "pw")
    (tmp_path / "pw").write_text("from-file\n")
    assert cfg.transport.resolved_password() == "from-file"


def test_peer_mode_without_a_listen_address_is_refused_at_start():
    cfg = Config()
    cfg.transport.mode = "peer"
    with pytest.raises(ConfigError, match="transport.listen"):
        cfg.transport.validate()


def test_the_deploy_example_is_what_secure_writes():
    import json

    import zenoh

    from common.security import access_control
    from tests.bus import ROOT
    example = zenoh.Config.from_file(str(ROOT / "deploy" / "router-acl.example.json5"))
    expected = access_control("crafter", {"learner": "learner", "actor": "actor", "alice": "labeller"})
    got = json.loads(example.get_json("access_control"))   # zenoh adds its defaults: compare what we set

    def view(acl):
        return ([{k: r[k] for k in ("id", "messages", "flows", "permission", "key_exprs")} for r in acl["rules"]],
                {s["id"]: s["usernames"] for s in acl["subjects"]},
                [(p["rules"], p["subjects"]) for p in acl["policies"]], acl["default_permission"])
    assert view(got) == view(expected)


def test_the_systemd_unit_runs_as_its_own_user():
    from tests.bus import ROOT
    unit = (ROOT / "deploy" / "hppg@.service").read_text()
    users = [line.split("=", 1)[1].strip() for line in unit.splitlines() if line.startswith("User=")]
    assert users == ["hppg"] and "NoNewPrivileges=yes" in unit and "transport.password_file" in unit


def test_with_mtls_a_client_needs_a_certificate_of_the_ca(tmp_path):
    endpoint = f"tls/127.0.0.1:{free_port()}"
    out = tmp_path / "mtls"
    cfg = Config()
    cfg.run.name = RUN
    cfg.transport.zenoh_config = str(make_secure_dir(out, RUN, [], [endpoint], ["alice"], mtls=True))
    router = open_router(cfg.transport, [endpoint])
    try:
        (tmp_path / "ca-only.json5").write_text('{transport: {link: {tls: {root_ca_certificate: "%s"}}}}'
                                                % (out / "ca.pem"))
        with pytest.raises(ConnectionError):
            Node(_cfg((out, endpoint), "alice", zenoh_config=str(tmp_path / "ca-only.json5")), "label", "alice",
                 handle_signals=False)
        Node(_cfg((out, endpoint), "alice"), "label", "alice", handle_signals=False).close()
    finally:
        router.close()


def test_bad_security_settings_fail_at_start_naming_the_setting(tmp_path):
    for setting, value, named in (("password_file", str(tmp_path / "missing"), "transport.password_file"),
                                  ("zenoh_config", str(tmp_path / "missing.json5"), "transport.zenoh_config"),
                                  ("password", "pw", "transport.user")):
        cfg = Config()
        if setting == "password_file":
            cfg.transport.user = "alice"
        setattr(cfg.transport, setting, value)
        with pytest.raises(ConfigError, match=named.replace(".", r"\.")):
            cfg.transport.validate()

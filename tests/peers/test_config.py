"""zenoh_config: the embedded default, validation, and user files (routers, auth, TLS)."""

from __future__ import annotations

import json
import shutil
import subprocess
import time

import pytest
import zenoh

from planner.peers import ConfigError, PeerBus, validate_endpoint, validate_swarm_name, zenoh_config
from tests.peers import samples as S
from tests.peers.conftest import WAIT_S, free_port, matched_publisher, wait_alive

pytestmark = pytest.mark.timeout(60)


def test_embedded_default_is_peer_on_loopback_without_multicast():
    conf = zenoh_config()
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(conf.get_json("connect/endpoints")) == []
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("transport/link/rx/max_message_size")) == 65536


@pytest.mark.parametrize("endpoint", [
    "tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/localhost:0", "udp/10.0.0.2:7447",
    "tls/router.example.org:7447", "quic/10.0.0.1:7447?iface=wlan0",
    "tcp/192.168.1.2:7447#iface=eth0", "unixsock-stream//tmp/zenoh.sock"])
def test_valid_endpoints_are_accepted(endpoint):
    assert validate_endpoint(endpoint) == endpoint


@pytest.mark.parametrize("endpoint", [
    "", "127.0.0.1:7447", "tcp/127.0.0.1", "tcp/127.0.0.1:99999", "http/1.2.3.4:80",
    "tcp/ 127.0.0.1:7447", "tcp/", "tcp/host:port", None, 7447])
def test_malformed_endpoints_are_rejected(endpoint):
    with pytest.raises(ConfigError):
        validate_endpoint(endpoint)


def test_bad_options_are_rejected_clearly():
    with pytest.raises(ConfigError, match="mode"):
        zenoh_config(mode="satellite")
    with pytest.raises(ConfigError, match="sequence"):
        zenoh_config(connect="tcp/127.0.0.1:7447")
    with pytest.raises(ConfigError, match="protocol"):
        zenoh_config(listen=["smtp/127.0.0.1:25"])
    with pytest.raises(ConfigError, match="bool"):
        zenoh_config(multicast_scouting="no")


def test_missing_unreadable_or_invalid_files_are_rejected(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        zenoh_config(config_file=tmp_path / "nope.json5")
    with pytest.raises(ConfigError, match="not a regular file"):
        zenoh_config(config_file=tmp_path)
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', listen: ")
    with pytest.raises(ConfigError, match="invalid"):
        zenoh_config(config_file=bad)
    unknown = tmp_path / "unknown.json5"
    unknown.write_text("{ mode: 'hovercraft' }")
    with pytest.raises(ConfigError, match="invalid"):
        zenoh_config(config_file=unknown)


@pytest.mark.parametrize("name", ["", "a/b", "a*", "**", "a$b", "a#", "a?", "@a", "a b", "x" * 33,
                                  "é"])
def test_bad_swarm_names_are_rejected(name):
    with pytest.raises(ValueError):
        validate_swarm_name(name)


def test_good_swarm_names_pass():
    for name in ("alpha", "Swarm-2", "lab_7", "x" * 32):
        assert validate_swarm_name(name) == name


def _file(tmp_path, name: str, conf: dict):
    path = tmp_path / name
    path.write_text(json.dumps(conf, indent=2))  # JSON is valid JSON5
    return path


def _exchange_one_plan(tx: PeerBus, rx: PeerBus) -> None:
    wait_alive(rx, {tx.vehicle_id})
    wait_alive(tx, {rx.vehicle_id})
    tx.publish_plan(S.plan(vehicle_id=tx.vehicle_id))
    assert rx.wait_until(lambda: rx.latest_plan(tx.vehicle_id) is not None, WAIT_S)


def test_a_config_file_is_used_as_written_and_keywords_override_it(tmp_path):
    port = free_port()
    path = tmp_path / "swarm.json5"
    path.write_text(f"""
    // a JSON5 file as a user writes it: comments, unquoted keys, trailing commas
    {{
      mode: 'peer',
      listen: {{ endpoints: ['tcp/127.0.0.1:{port}'], }},
      scouting: {{ multicast: {{ enabled: false }} }},
    }}
    """)
    conf = zenoh_config(config_file=path)
    assert json.loads(conf.get_json("listen/endpoints")) == [f"tcp/127.0.0.1:{port}"]
    overridden = zenoh_config(config_file=path, connect=["tcp/127.0.0.1:1"])
    assert json.loads(overridden.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1"]
    with PeerBus("alpha", 2).open(conf) as a, \
            PeerBus("alpha", 3).open(zenoh_config(connect=[f"tcp/127.0.0.1:{port}"])) as b:
        _exchange_one_plan(b, a)


def test_router_mode_session_relays_between_clients():
    port = free_port()
    router = zenoh.open(zenoh_config(mode="router", listen=[f"tcp/127.0.0.1:{port}"]))
    try:
        client = dict(mode="client", listen=[], connect=[f"tcp/127.0.0.1:{port}"])
        with PeerBus("alpha", 2).open(zenoh_config(**client)) as a, \
                PeerBus("alpha", 3).open(zenoh_config(**client)) as b:
            _exchange_one_plan(b, a)
    finally:
        router.close()


def test_user_password_auth_from_a_file_admits_members_only(tmp_path):
    port = free_port()
    dictionary = tmp_path / "users.txt"
    dictionary.write_text("vehicle2:secret2\nvehicle3:secret3\n")

    def auth(user, password, **link):
        return {"mode": "peer", **link, "scouting": {"multicast": {"enabled": False}},
                "transport": {"auth": {"usrpwd": {"user": user, "password": password,
                                                  "dictionary_file": str(dictionary)}}}}
    hub = _file(tmp_path, "v2.json5", auth("vehicle2", "secret2",
                                           listen={"endpoints": [f"tcp/127.0.0.1:{port}"]}))
    member = _file(tmp_path, "v3.json5", auth("vehicle3", "secret3", listen={"endpoints": []},
                                              connect={"endpoints": [f"tcp/127.0.0.1:{port}"]}))
    intruder = _file(tmp_path, "x.json5", auth("vehicle3", "guess", listen={"endpoints": []},
                                               connect={"endpoints": [f"tcp/127.0.0.1:{port}"]}))
    with PeerBus("alpha", 2).open(zenoh_config(config_file=hub)) as a, \
            PeerBus("alpha", 3).open(zenoh_config(config_file=member)) as b:
        _exchange_one_plan(b, a)
        for conf in (zenoh_config(config_file=intruder),
                     zenoh_config(listen=[], connect=[f"tcp/127.0.0.1:{port}"])):
            s = zenoh.open(conf)
            try:
                assert s.info.peers_zid() == []   # the handshake was refused
            finally:
                s.close()
        assert a.alive() == {2, 3}


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI for test certs")
def test_tls_endpoint_from_a_file_requires_the_ca(tmp_path):
    def ssl(*args):
        subprocess.run(["openssl", *args], cwd=tmp_path, check=True, capture_output=True)
    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
        "-days", "2", "-subj", "/CN=cg-test-ca")
    ssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "srv.key", "-out", "srv.csr",
        "-subj", "/CN=localhost")
    (tmp_path / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    ssl("x509", "-req", "-in", "srv.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
        "-out", "srv.pem", "-days", "2", "-extfile", "ext.cnf")
    port = free_port()
    server = _file(tmp_path, "server.json5", {
        "mode": "peer", "listen": {"endpoints": [f"tls/localhost:{port}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": {"listen_private_key": str(tmp_path / "srv.key"),
                                       "listen_certificate": str(tmp_path / "srv.pem")}}}})
    client = _file(tmp_path, "client.json5", {
        "mode": "peer", "listen": {"endpoints": []},
        "connect": {"endpoints": [f"tls/localhost:{port}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": {"root_ca_certificate": str(tmp_path / "ca.pem")}}}})
    with PeerBus("alpha", 2).open(zenoh_config(config_file=server)) as a, \
            PeerBus("alpha", 3).open(zenoh_config(config_file=client)) as b:
        _exchange_one_plan(b, a)
        for endpoint in (f"tls/localhost:{port}", f"tcp/127.0.0.1:{port}"):
            s = zenoh.open(zenoh_config(listen=[], connect=[endpoint]))  # no CA / no TLS
            try:
                assert s.info.peers_zid() == []
            finally:
                s.close()


def test_access_control_from_a_file_stops_a_member_publishing_as_another(tmp_path):
    """ACL on the receiving node (here vehicle 2's peer; in a routed swarm, the router):
    subject vehicle3 may put only on cg/alpha/*/3.  A forged plan of vehicle 4 published by
    vehicle3's session never arrives, while its own plan, sent after it on the same session
    with the same QoS (so it would arrive later), does."""
    port = free_port()
    dictionary = tmp_path / "users.txt"
    dictionary.write_text("vehicle2:secret2\nvehicle3:secret3\n")
    everything = ["put", "liveliness_token", "declare_subscriber",
                  "declare_liveliness_subscriber", "liveliness_query"]
    acl = {
        "enabled": True, "default_permission": "deny",
        "rules": [
            {"id": "own-keys", "permission": "allow", "flows": ["ingress"],
             "messages": ["put", "liveliness_token"], "key_exprs": ["cg/alpha/*/3"]},
            {"id": "subscribe", "permission": "allow", "flows": ["ingress"],
             "messages": ["declare_subscriber", "declare_liveliness_subscriber",
                          "liveliness_query"], "key_exprs": ["cg/alpha/**"]},
            {"id": "deliver", "permission": "allow", "flows": ["egress"],
             "messages": everything, "key_exprs": ["cg/alpha/**"]},
        ],
        "subjects": [{"id": "v3", "usernames": ["vehicle3"]}],
        "policies": [{"rules": ["own-keys", "subscribe", "deliver"], "subjects": ["v3"]}],
    }

    def conf(user, password, **extra):
        return {"mode": "peer", "scouting": {"multicast": {"enabled": False}},
                "transport": {"auth": {"usrpwd": {"user": user, "password": password,
                                                  "dictionary_file": str(dictionary)}}},
                **extra}
    hub = _file(tmp_path, "v2.json5", conf("vehicle2", "secret2", access_control=acl,
                                           listen={"endpoints": [f"tcp/127.0.0.1:{port}"]}))
    v3 = _file(tmp_path, "v3.json5", conf("vehicle3", "secret3", listen={"endpoints": []},
                                          connect={"endpoints": [f"tcp/127.0.0.1:{port}"]}))
    with PeerBus("alpha", 2).open(zenoh_config(config_file=hub)) as a, \
            PeerBus("alpha", 3).open(zenoh_config(config_file=v3)) as b:
        _exchange_one_plan(b, a)                       # allowed both ways
        b.wait_until(lambda: 2 in b.alive(), WAIT_S)
        a.publish_plan(S.plan(vehicle_id=2, seq=3))
        assert b.wait_until(lambda: b.latest_plan(2) is not None, WAIT_S)
        raw = zenoh.open(zenoh_config(config_file=v3))
        try:
            forged = matched_publisher(raw, "cg/alpha/plan/4")   # the route exists...
            own = matched_publisher(raw, "cg/alpha/plan/3")
            forged.put(S.plan(vehicle_id=4, seq=1).encode())     # ...but the ACL drops it
            own.put(S.plan(vehicle_id=3, seq=50).encode())
            assert a.wait_until(lambda: a.latest_plan(3).seq == 50, WAIT_S)
        finally:
            raw.close()
        assert a.latest_plan(4) is None
        assert a.counters()["plan.received"] == 2      # b's plan and the raw plan/3


def _swarm_acl(members: dict[int, str]) -> dict:
    """Default-deny ACL of the listening node: each member user may put (and declare its
    token) only on its own keys, subscribe to the swarm's keys, and be delivered them."""
    rules = [
        {"id": "subscribe", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber",
                      "liveliness_query"], "key_exprs": ["cg/alpha/**"]},
        {"id": "deliver", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "liveliness_token", "declare_subscriber",
                      "declare_liveliness_subscriber", "liveliness_query"],
         "key_exprs": ["cg/alpha/**"]},
    ]
    subjects, policies = [], []
    for vid, user in members.items():
        rules.append({"id": f"own-{vid}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["put", "liveliness_token"], "key_exprs": [f"cg/alpha/*/{vid}"]})
        subjects.append({"id": f"v{vid}", "usernames": [user]})
        policies.append({"rules": [f"own-{vid}", "subscribe", "deliver"], "subjects": [f"v{vid}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def test_unknown_sessions_can_neither_publish_plans_nor_read_them(tmp_path):
    """User/password and a default-deny ACL on the listening node (vehicle 2).  Vehicle 3 is
    a member.  Three strangers: no credentials, a wrong password, and valid credentials of a
    user the ACL does not know (``guest``: authenticated, so it has a transport, but no
    policy).  Each subscribes to ``cg/alpha/**`` and publishes a plan of vehicle 3 with a
    high sequence number on vehicle 3's key, i.e. one the swarm would accept.  None of them
    receives anything while the members' plans flow both ways, and vehicle 2 never sees the
    forged plans (had one arrived, vehicle 3's later, lower sequence numbers would be
    rejected as replays)."""
    port = free_port()
    dictionary = tmp_path / "users.txt"
    dictionary.write_text("vehicle2:secret2\nvehicle3:secret3\nguest:guest\n")

    def conf(name, user=None, password=None, **extra):
        c = {"mode": "peer", "scouting": {"multicast": {"enabled": False}}, **extra}
        if user is not None:
            c["transport"] = {"auth": {"usrpwd": {"user": user, "password": password,
                                                  "dictionary_file": str(dictionary)}}}
        return zenoh_config(config_file=_file(tmp_path, name, c))
    connect = dict(listen={"endpoints": []}, connect={"endpoints": [f"tcp/127.0.0.1:{port}"]})
    hub = conf("v2.json5", "vehicle2", "secret2", access_control=_swarm_acl({3: "vehicle3"}),
               listen={"endpoints": [f"tcp/127.0.0.1:{port}"]})
    strangers = {"no credentials": conf("anon.json5", **connect),
                 "wrong password": conf("wrong.json5", "vehicle3", "guess", **connect),
                 "unknown user": conf("guest.json5", "guest", "guest", **connect)}
    with PeerBus("alpha", 2).open(hub) as a, \
            PeerBus("alpha", 3).open(conf("v3.json5", "vehicle3", "secret3", **connect)) as b:
        _exchange_one_plan(b, a)
        sessions, heard = {}, {name: [] for name in strangers}
        try:
            for name, c in strangers.items():
                s = sessions[name] = zenoh.open(c)
                s.declare_subscriber("cg/alpha/**", lambda sample, n=name: heard[n].append(
                    str(sample.key_expr)), allowed_origin=zenoh.Locality.REMOTE)
                s.liveliness().declare_subscriber(
                    "cg/alpha/alive/*", lambda sample, n=name: heard[n].append(
                        str(sample.key_expr)), history=True)
                s.put("cg/alpha/plan/3", S.plan(vehicle_id=3, seq=1000).encode(),
                      congestion_control=zenoh.CongestionControl.BLOCK)
                s.put("cg/alpha/plan/7", S.plan(vehicle_id=7, seq=1000).encode(),
                      congestion_control=zenoh.CongestionControl.BLOCK)
            assert sessions["no credentials"].info.peers_zid() == []
            assert sessions["wrong password"].info.peers_zid() == []
            assert len(sessions["unknown user"].info.peers_zid()) == 1   # authenticated...
            # ...yet, like the others, it hears nothing while the members' plans flow
            for seq in range(2, 12):
                a.publish_plan(S.plan(vehicle_id=2, seq=seq))
                b.publish_plan(S.plan(vehicle_id=3, seq=seq))
            assert b.wait_until(lambda: b.latest_plan(2) is not None
                                and b.latest_plan(2).seq == 11, WAIT_S)
            assert a.wait_until(lambda: a.latest_plan(3) is not None
                                and a.latest_plan(3).seq == 11, WAIT_S)
            time.sleep(0.5)   # leave time for anything the ACL would have let through
            assert heard == {name: [] for name in strangers}
            c = a.counters()
            assert c.get("plan.rejected.stale_replayed", 0) == 0      # no seq 1000 arrived
            assert a.latest_plan(7) is None and set(a.latest_plans()) == {3}
            assert a.alive() == {2, 3}
        finally:
            for s in sessions.values():
                s.close()

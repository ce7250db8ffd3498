"""Zenoh security (issue 13 §2): TLS, mutual TLS, user/password authentication and access control
through Zenoh's own config, and the SDK's check that replies come from the planner it discovered.

The daemons run the example configs of docs/zenoh/ as they are, but for the folder of their files
(``/etc/magician/zenoh`` becomes a tmp folder) and their port. Certificates are made here with
``cryptography`` (no openssl needed); the one test of docs/zenoh/make-certs.sh needs openssl.
Everything is on loopback. A refused client is refused at once: ``zenoh.open`` fails in client mode
(the SDK raises :class:`PlannerUnavailable`), or, in peer mode, it opens but never sees the planner.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import logging
import shutil
import subprocess
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Callable

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from conftest import Daemon
from magician.client import PlannerClient, PlannerUnavailable
from magician.client.trust import (
    PlannerOwners,
    alive_selector,
    is_from,
    owned_alive_key,
    owner_of,
    replier_of,
)
from magician.schemas import HealthReply, alive_key, pack, procedure_key, queryable_key, unpack
from magician.simulator import daemon as service_process

EXAMPLES = Path(__file__).resolve().parents[1] / "docs" / "zenoh"
EXAMPLE_DIR = "/etc/magician/zenoh"  # where the examples expect their files
PASSWORDS = {"robot-1": "change-me", "robot-2": "robot-2-password", "planner-lab": "planner-lab-password"}
REFUSED_WITHIN_S = 2.0  # a refused client must know it within this
PLANNER = "sec"


# ---------------------------------------------------------------------------------- helpers


def make_pki(folder: Path, clients: tuple[str, ...] = ("robot-1",), ca_name: str = "magician-test-ca") -> Path:
    """The files of make-certs.sh (CA, server certificate for localhost and 127.0.0.1, one client
    certificate per name) and a credentials.txt of PASSWORDS, in ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    issuer = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, ca_name)])
    ca = (
        x509.CertificateBuilder().subject_name(issuer).issuer_name(issuer).public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
                                     encipher_only=False, decipher_only=False), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    (folder / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))

    def leaf(name: str, usage, san: list) -> None:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(issuer).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
            .add_extension(x509.SubjectAlternativeName(san), critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        (folder / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        (folder / f"{name}-key.pem").write_bytes(key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))

    leaf("server", ExtendedKeyUsageOID.SERVER_AUTH,
         [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))])
    for name in clients:
        leaf(name, ExtendedKeyUsageOID.CLIENT_AUTH, [x509.DNSName(name)])
    (folder / "credentials.txt").write_text("".join(f"{user}:{pw}\n" for user, pw in PASSWORDS.items()))
    return folder


def example(name: str, folder: Path) -> Path:
    """docs/zenoh/<name> with its files looked for in ``folder``, written there."""
    path = folder / name
    path.write_text((EXAMPLES / name).read_text().replace(EXAMPLE_DIR, str(folder)))
    return path


def client_config(name: str, folder: Path, endpoint: str, **usrpwd: str | None) -> zenoh.Config:
    """An example client config connecting to ``endpoint``; ``usrpwd`` overrides its user/password."""
    config = zenoh.Config.from_file(str(example(name, folder)))
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    for key, value in usrpwd.items():
        config.insert_json5(f"transport/auth/usrpwd/{key}", json.dumps(value))
    return config


def peer_config(config: zenoh.Config, listen: str = "tcp/127.0.0.1:0") -> zenoh.Config:
    """``config`` in peer mode, listening on ``listen`` (how a client is NOT meant to run)."""
    config.insert_json5("mode", '"peer"')
    config.insert_json5("listen/endpoints", json.dumps([listen]))
    return config


def start_secured_daemon(log_dir: Path, daemon_example: str, pki: Path, probe: Callable[[str], zenoh.Config],
                         planner: str = PLANNER) -> Daemon:
    """``magician-service --zenoh-config <example>`` on a free TLS port, ready. ``probe(endpoint)``
    is the client config used to wait for it (conftest's start_daemon probes in plain TCP)."""
    endpoint = f"tls/127.0.0.1:{service_process.free_loopback_port()}"
    log_dir.mkdir(parents=True, exist_ok=True)
    process = service_process.start_daemon(
        endpoint, planner, "cpu", log_dir / "stdout.txt", stderr_path=log_dir / "stderr.txt",
        extra_args=["--zenoh-config", str(example(daemon_example, pki))],
    )
    daemon = Daemon(endpoint=endpoint, planner=planner, process=process, log_dir=log_dir)
    deadline = time.monotonic() + 60.0
    while True:  # client mode: open() fails until the daemon listens
        try:
            with PlannerClient(planner=planner, zenoh_config=probe(endpoint), timeout=5.0) as client:
                service_process.wait_until_ready(client, max(1.0, deadline - time.monotonic()), process)
            return daemon
        except PlannerUnavailable:
            if process.poll() is not None or time.monotonic() > deadline:
                daemon.stop()
                raise RuntimeError(f"secured daemon did not become ready; stderr:\n{daemon.stderr}") from None
            time.sleep(0.2)


def refused_at_open(config: zenoh.Config) -> float:
    """Seconds until PlannerClient(zenoh_config=config) raised PlannerUnavailable (fails otherwise)."""
    t0 = time.monotonic()
    with pytest.raises(PlannerUnavailable, match="Unable to connect"):
        PlannerClient(planner=PLANNER, zenoh_config=config).close()
    return time.monotonic() - t0


class Rogue:
    """A Zenoh session that poses as planner ``planner``: a queryable on its keys that records every
    query and answers ``b"rogue"``, a plain and an owned liveliness token (unless ``tokens`` is
    false: a stray queryable), and status puts."""

    def __init__(self, config: zenoh.Config, planner: str = PLANNER, tokens: bool = True):
        self.planner = planner
        self.queries: list[str] = []
        self._session = zenoh.open(config)
        self.zid = str(self._session.info.zid())
        self._queryable = self._session.declare_queryable(queryable_key(planner), zenoh.handlers.FifoChannel(16))
        self._tokens = [self._session.liveliness().declare_token(key)
                        for key in (alive_key(planner), owned_alive_key(planner, self.zid)) if tokens]
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        for query in self._queryable:  # ends when the session closes
            with query:
                self.queries.append(str(query.key_expr))
                query.reply(query.key_expr, b"rogue")

    def publish_status(self) -> None:
        self._session.put(f"{alive_key(self.planner).rsplit('/', 1)[0]}/status", b"rogue status")

    def close(self) -> None:
        self._session.close()
        self._thread.join(timeout=5.0)

    def __enter__(self) -> "Rogue":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def eventually(check: Callable[[], bool], within_s: float = 5.0) -> bool:
    """Whether ``check()`` becomes true within ``within_s`` seconds (declarations take a moment to
    propagate, longer on a loaded machine)."""
    deadline = time.monotonic() + within_s
    while not check():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def replies(session: zenoh.Session, key: str, payload: bytes) -> list:
    """Every reply to one query, as a naive caller that asks all queryables and keeps all answers."""
    return list(session.get(key, payload=payload, timeout=5.0, target=zenoh.QueryTarget.ALL,
                            consolidation=zenoh.ConsolidationMode.NONE))


# ---------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    return make_pki(tmp_path_factory.mktemp("pki"), clients=("robot-1", "robot-2"))


def _secured(tmp_path_factory, pki, daemon_file: str, client_file: str):
    """A daemon started with one of the example configs, probed with its client config."""
    d = start_secured_daemon(tmp_path_factory.mktemp(daemon_file.split("-")[0]), daemon_file, pki,
                             lambda ep: client_config(client_file, pki, ep))
    yield d
    assert d.stop() == 0, d.stderr


@pytest.fixture(scope="module")
def userpass_daemon(pki, tmp_path_factory):
    yield from _secured(tmp_path_factory, pki, "userpass-daemon.json5", "userpass-client.json5")


@pytest.fixture(scope="module")
def mtls_daemon(pki, tmp_path_factory):
    yield from _secured(tmp_path_factory, pki, "mtls-daemon.json5", "mtls-client.json5")


@pytest.fixture(scope="module")
def acl_daemon(pki, tmp_path_factory):
    yield from _secured(tmp_path_factory, pki, "acl-daemon.json5", "userpass-client.json5")


# ---------------------------------------------------------------------------------- examples


@pytest.mark.parametrize("name", sorted(p.name for p in EXAMPLES.glob("*.json5")))
def test_example_config_loads_and_keeps_to_the_secure_topology(name):
    config = zenoh.Config.from_file(str(EXAMPLES / name))
    assert json.loads(config.get_json("transport/shared_memory/enabled")) is False
    if "daemon" in name:  # a router that listens on TLS only and tells nobody where others listen
        assert json.loads(config.get_json("mode")) == "router"
        assert all(ep.startswith("tls/") for ep in json.loads(config.get_json("listen/endpoints")))
        assert json.loads(config.get_json("scouting/gossip/enabled")) is False
    else:  # a client that does not listen
        assert json.loads(config.get_json("mode")) == "client"
        assert all(ep.startswith("tls/") for ep in json.loads(config.get_json("connect/endpoints")))


def test_every_example_pair_opens_with_generated_files(pki):
    """The daemon examples open as they are (files found, ACL accepted), and their clients connect."""
    pairs = {"tls-daemon.json5": ("tls-client.json5", {}), "mtls-daemon.json5": ("mtls-client.json5", {}),
             "userpass-daemon.json5": ("userpass-client.json5", {}), "acl-daemon.json5": ("userpass-client.json5", {})}
    for daemon_name, (client_name, usrpwd) in pairs.items():
        endpoint = f"tls/127.0.0.1:{service_process.free_loopback_port()}"
        server = zenoh.Config.from_file(str(example(daemon_name, pki)))
        server.insert_json5("listen/endpoints", json.dumps([endpoint]))
        with zenoh.open(server) as router, zenoh.open(client_config(client_name, pki, endpoint, **usrpwd)) as client:
            assert str(router.info.zid()) in {str(z) for z in client.info.routers_zid()}, daemon_name


@pytest.mark.skipif(shutil.which("openssl") is None, reason="make-certs.sh needs openssl")
def test_make_certs_script_makes_files_that_mutual_tls_accepts(tmp_path):
    folder = tmp_path / "made"
    subprocess.run(["sh", str(EXAMPLES / "make-certs.sh"), str(folder), "DNS:localhost,IP:127.0.0.1", "robot-1"],
                   check=True, capture_output=True, timeout=30)
    assert (folder / "ca-key.pem").stat().st_mode & 0o077 == 0  # private keys are the owner's only
    endpoint = f"tls/127.0.0.1:{service_process.free_loopback_port()}"
    server = zenoh.Config.from_file(str(example("mtls-daemon.json5", folder)))
    server.insert_json5("listen/endpoints", json.dumps([endpoint]))
    with zenoh.open(server) as router, zenoh.open(client_config("mtls-client.json5", folder, endpoint)) as client:
        assert str(router.info.zid()) in {str(z) for z in client.info.routers_zid()}


# ---------------------------------------------------------------------------------- TLS + user/password


def test_client_with_credentials_gets_health_over_tls(userpass_daemon, pki):
    config = client_config("userpass-client.json5", pki, userpass_daemon.endpoint)
    t0 = time.monotonic()
    with PlannerClient(planner=PLANNER, zenoh_config=config, timeout=5.0) as client:
        opened_s = time.monotonic() - t0  # TCP + TLS handshake + user/password exchange
        client.wait_until_ready(timeout=5.0)
        assert client.health().planner == PLANNER
    assert opened_s < 1.0


@pytest.mark.parametrize("usrpwd", [{"password": "wrong"}, {"user": "nobody", "password": "change-me"},
                                    {"user": None, "password": None}], ids=["wrong-password", "unknown-user", "none"])
def test_client_without_valid_credentials_is_refused_at_once(userpass_daemon, pki, usrpwd):
    config = client_config("userpass-client.json5", pki, userpass_daemon.endpoint, **usrpwd)
    assert refused_at_open(config) < REFUSED_WITHIN_S


def test_plain_tcp_to_the_tls_port_is_refused_at_once(userpass_daemon, pki):
    config = client_config("userpass-client.json5", pki, userpass_daemon.endpoint.replace("tls/", "tcp/", 1))
    assert refused_at_open(config) < REFUSED_WITHIN_S


def test_server_certificate_from_another_ca_is_refused(userpass_daemon, tmp_path):
    other = make_pki(tmp_path / "other", ca_name="someone-else")  # the client trusts a CA that did not sign the daemon
    assert refused_at_open(client_config("userpass-client.json5", other, userpass_daemon.endpoint)) < REFUSED_WITHIN_S


def test_refused_peer_opens_but_never_sees_the_planner(userpass_daemon, pki):
    """In peer mode zenoh.open succeeds whoever answers (it retries in the background): the wrong
    password shows as a planner that never announces itself, and queries with no reply."""
    config = peer_config(client_config("userpass-client.json5", pki, userpass_daemon.endpoint, password="wrong"))
    with PlannerClient(planner=PLANNER, zenoh_config=config, timeout=1.0) as client:
        with pytest.raises(PlannerUnavailable):
            client.wait_until_ready(timeout=1.5)
        assert replies(client.zenoh_session, procedure_key(PLANNER, "health"), pack({})) == []


# ---------------------------------------------------------------------------------- mutual TLS


def test_client_with_certificate_gets_health_over_mutual_tls(mtls_daemon, pki):
    with PlannerClient(planner=PLANNER, zenoh_config=client_config("mtls-client.json5", pki, mtls_daemon.endpoint),
                       timeout=5.0) as client:
        client.wait_until_ready(timeout=5.0)
        assert client.health().planner == PLANNER


def test_client_without_certificate_is_refused_by_mutual_tls(mtls_daemon, pki):
    config = client_config("tls-client.json5", pki, mtls_daemon.endpoint)  # trusts the daemon, shows no certificate
    assert refused_at_open(config) < REFUSED_WITHIN_S


def test_client_certificate_from_another_ca_is_refused_by_mutual_tls(mtls_daemon, pki, tmp_path):
    other = make_pki(tmp_path / "other", ca_name="someone-else")
    config = client_config("mtls-client.json5", pki, mtls_daemon.endpoint)
    config.insert_json5("transport/link/tls/connect_certificate", json.dumps(str(other / "robot-1.pem")))
    config.insert_json5("transport/link/tls/connect_private_key", json.dumps(str(other / "robot-1-key.pem")))
    assert refused_at_open(config) < REFUSED_WITHIN_S


# ---------------------------------------------------------------------------------- access control


def test_acl_keeps_an_authenticated_rogue_from_serving_the_planner(acl_daemon, pki, small_spec):
    """robot-2 has valid credentials. As a client and as a listening peer it declares a queryable on
    magician/<planner>/@v1/**, the planner's liveliness tokens and a status: the router drops them
    all, so robot-1 sees only the real planner, and the rogues get no query."""
    ep = acl_daemon.endpoint
    rogue_config = {"user": "robot-2", "password": PASSWORDS["robot-2"]}
    with Rogue(client_config("userpass-client.json5", pki, ep, **rogue_config)) as rogue_client, \
            Rogue(peer_config(client_config("userpass-client.json5", pki, ep, **rogue_config))) as rogue_peer, \
            PlannerClient(planner=PLANNER, zenoh_config=client_config("userpass-client.json5", pki, ep),
                          timeout=10.0) as client:
        client.wait_until_ready(timeout=5.0)
        tokens = client.zenoh_session.liveliness().declare_subscriber(alive_selector(PLANNER), history=True)
        status = client.zenoh_session.declare_subscriber(f"magician/{PLANNER}/@v1/status",
                                                         zenoh.handlers.FifoChannel(8))
        time.sleep(0.3)  # declarations propagated (they were denied, so there is nothing to wait for but time)
        rogue_client.publish_status()
        rogue_peer.publish_status()

        assert client.health().planner == PLANNER
        with client.create_session(small_spec()) as session:
            assert session.state().n_frames == 0
        all_replies = replies(client.zenoh_session, procedure_key(PLANNER, "health"), pack({}))
        router = [str(z) for z in client.zenoh_session.info.routers_zid()]  # client mode: the daemon, only

        seen = set()
        while (sample := tokens.try_recv()) is not None:
            seen.add(owner_of(sample) or str(sample.key_expr))
        assert status.try_recv() is None
        tokens.undeclare()
        status.undeclare()
    assert rogue_client.queries == [] and rogue_peer.queries == []
    assert len(router) == 1 and [replier_of(r) for r in all_replies] == router
    assert rogue_client.zid not in seen and rogue_peer.zid not in seen


def test_acl_lets_the_named_remote_planner_serve_its_own_keys_only(acl_daemon, pki):
    """planner-lab (a daemon elsewhere, connected to this router) may serve magician/lab/@v1/**,
    and is refused on the local planner's keys like anyone else."""
    ep = acl_daemon.endpoint
    lab_config = {"user": "planner-lab", "password": PASSWORDS["planner-lab"]}
    with Rogue(client_config("userpass-client.json5", pki, ep, **lab_config), planner="lab") as lab, \
            Rogue(client_config("userpass-client.json5", pki, ep, **lab_config)) as lab_posing, \
            zenoh.open(client_config("userpass-client.json5", pki, ep)) as robot:
        assert eventually(lambda: replies(robot, procedure_key("lab", "health"), b"") != [])
        from_lab = replies(robot, procedure_key("lab", "health"), b"")
        from_local = replies(robot, procedure_key(PLANNER, "health"), pack({}))
    assert [r.ok.payload.to_bytes() for r in from_lab] == [b"rogue"] and lab.queries
    assert lab_posing.queries == [] and len(from_local) == 1 and HealthReply.model_validate(
        unpack(from_local[0].ok.payload.to_bytes())).planner == PLANNER


@pytest.mark.parametrize("gossip", [True, False], ids=["gossip-on", "gossip-off"])
def test_gossip_would_let_a_rogue_peer_reach_peer_mode_robots_past_the_acl(pki, gossip):
    """Why the daemon examples turn gossip off and clients run in client mode: under mutual TLS and
    the ACL, a robot in PEER mode learns the other peers' addresses from the router's gossip and
    connects to them directly, where the router's ACL never sees the traffic."""
    endpoint = f"tls/127.0.0.1:{service_process.free_loopback_port()}"
    router_config = zenoh.Config.from_file(str(example("mtls-daemon.json5", pki)))
    router_config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    acl = zenoh.Config.from_file(str(example("acl-daemon.json5", pki))).get_json("access_control")
    router_config.insert_json5("access_control", acl)
    router_config.insert_json5("scouting/gossip/enabled", json.dumps(gossip))
    robot_config = peer_config(client_config("mtls-client.json5", pki, endpoint))
    rogue_config = peer_config(client_config("mtls-client.json5", pki, endpoint))  # robot-2: a valid certificate
    rogue_config.insert_json5("transport/link/tls/connect_certificate", json.dumps(str(pki / "robot-2.pem")))
    rogue_config.insert_json5("transport/link/tls/connect_private_key", json.dumps(str(pki / "robot-2-key.pem")))
    with zenoh.open(router_config), Rogue(rogue_config) as rogue, zenoh.open(robot_config) as robot:
        direct = eventually(lambda: rogue.zid in {str(z) for z in robot.info.peers_zid()}, 5.0 if gossip else 1.0)
        replies(robot, procedure_key(PLANNER, "health"), pack({}))
    assert bool(rogue.queries) == direct == gossip


# ---------------------------------------------------------------------------------- replier check


def _sample(key: str, put: bool = True):
    return SimpleNamespace(key_expr=key, kind=zenoh.SampleKind.PUT if put else zenoh.SampleKind.DELETE)


def _reply(zid: str | None):
    return SimpleNamespace(replier_id=None if zid is None else SimpleNamespace(zid=zid, eid=6))


def test_owner_of_reads_the_zid_of_an_owned_token_only():
    assert owned_alive_key("p", "8e48") == "magician/p/@v1/alive/8e48"
    zid = "8e480467dcfe638cbedae1b93d647627"
    assert owner_of(_sample(owned_alive_key("p", zid))) == zid
    for key in (alive_key("p"), "magician/p/@v1/alive/NOT-HEX", "magician/p/@v2/alive/8e48", "other/p/@v1/alive/8e48",
                "magician/p/@v1/sessions/8e48", "magician/p/@v1/alive/8e48/x"):
        assert owner_of(_sample(key)) is None, key
    with pytest.raises(ValueError):
        owned_alive_key("p", "not a zid")


def test_is_from_takes_only_the_owners_replies():
    assert is_from(_reply("aa"), {"aa", "bb"}) and not is_from(_reply("cc"), {"aa"})
    assert not is_from(_reply(None), {"aa"})  # Zenoh's own Timeout error has no replier
    assert replier_of(_reply("aa")) == "aa" and replier_of(_reply(None)) is None


def test_planner_owners_follow_tokens_and_warn_once_per_foreign_replier(caplog):
    owners = PlannerOwners("p")
    assert not owners.ready and owners.accepts(_reply("cc"))  # nothing known yet: nothing to check
    owners.update(_sample(alive_key("p")))
    assert owners.ready and owners.accepts(_reply("cc"))  # a daemon that does not name itself
    owners.update(_sample(owned_alive_key("p", "aa")))
    with caplog.at_level(logging.WARNING, logger="magician.client"):
        assert owners.accepts(_reply("aa")) and owners.accepts(_reply(None))
        assert not owners.accepts(_reply("cc")) and not owners.accepts(_reply("cc"))
    assert [r.getMessage().count("cc") for r in caplog.records] == [1]
    with caplog.at_level(logging.WARNING, logger="magician.client"):
        owners.update(_sample(owned_alive_key("p", "bb")))  # a second daemon under the same name
    assert "2 Zenoh nodes" in caplog.records[-1].getMessage() and owners.owners == {"aa", "bb"}
    owners.update(_sample(owned_alive_key("p", "aa"), put=False))
    owners.update(_sample(owned_alive_key("p", "bb"), put=False))
    owners.update(_sample(alive_key("p"), put=False))
    assert not owners.ready and owners.owners == frozenset()


def test_owner_of_reads_a_real_liveliness_token_and_the_selector_matches_both():
    endpoint = service_process.loopback_endpoint()
    base = {"scouting": {"multicast": {"enabled": False}}, "transport": {"shared_memory": {"enabled": False}}}
    server = zenoh.Config.from_json5(json.dumps({**base, "mode": "peer", "listen": {"endpoints": [endpoint]}}))
    client = zenoh.Config.from_json5(json.dumps({**base, "mode": "client", "connect": {"endpoints": [endpoint]}}))
    with zenoh.open(server) as planner, zenoh.open(client) as robot:
        zid = str(planner.info.zid())
        tokens = [planner.liveliness().declare_token(alive_key("p")),
                  planner.liveliness().declare_token(owned_alive_key("p", zid))]
        sub = robot.liveliness().declare_subscriber(alive_selector("p"), history=True)
        samples, deadline = [], time.monotonic() + 5.0
        while len(samples) < 2 and time.monotonic() < deadline:
            sample = sub.try_recv()
            samples.append(sample) if sample is not None else time.sleep(0.02)
        assert all(s.source_info is None for s in samples)  # why the token has to name its owner
        assert sorted(str(owner_of(s)) for s in samples) == sorted([zid, "None"])
        sub.undeclare()
        for token in tokens:
            token.undeclare()


def test_without_acl_a_naive_get_gets_the_rogue_reply_too_and_is_from_drops_it(daemon):
    """No access control (the default daemon): a rogue peer's queryable on the planner's keys gets
    the query and answers; a caller that keeps every reply sees both, and only the planner's passes
    is_from with the planner as owner."""
    robot_config = {"mode": "client", "connect": {"endpoints": [daemon.endpoint]},
                    "scouting": {"multicast": {"enabled": False}}, "transport": {"shared_memory": {"enabled": False}}}
    with zenoh.open(zenoh.Config.from_json5(json.dumps(robot_config))) as robot:
        planner_zid = [str(z) for z in robot.info.peers_zid()]  # client mode: the daemon is its only peer
        assert len(planner_zid) == 1
        with Rogue(_rogue_peer_config(daemon.endpoint), planner=daemon.planner) as rogue:
            key = procedure_key(daemon.planner, "health")
            assert eventually(lambda: len(replies(robot, key, pack({}))) == 2)
            rogue.queries.clear()
            got = replies(robot, key, pack({}))
    assert rogue.queries == [key]
    assert sorted(replier_of(r) for r in got) == sorted([planner_zid[0], rogue.zid])
    trusted = [r for r in got if is_from(r, set(planner_zid))]
    assert len(trusted) == 1
    assert HealthReply.model_validate(unpack(trusted[0].ok.payload.to_bytes())).planner == daemon.planner
    assert [r.ok.payload.to_bytes() for r in got if not is_from(r, set(planner_zid))] == [b"rogue"]


def _names_itself(client: PlannerClient) -> list[str | None]:
    """owner_of() of every liveliness token of the client's planner (None for the plain one)."""
    return [owner_of(r.ok) for r in client.zenoh_session.liveliness().get(alive_selector(client.planner), timeout=2.0)
            if r.ok is not None]


def _rogue_peer_config(endpoint: str) -> zenoh.Config:
    return zenoh.Config.from_json5(json.dumps({
        "mode": "peer", "connect": {"endpoints": [endpoint]}, "listen": {"endpoints": ["tcp/127.0.0.1:0"]},
        "scouting": {"multicast": {"enabled": False}}, "transport": {"shared_memory": {"enabled": False}}}))


def test_client_takes_only_the_planners_replies_and_warns_at_most_once_per_stranger(daemon, caplog):
    """A stray queryable on the planner's keys (no token) gets every query, but the SDK answers from
    the planner's reply only, and says so at most once (only when the stray reply comes first: the
    call returns at the planner's reply)."""
    with PlannerClient(daemon.endpoint, planner=daemon.planner, timeout=5.0) as client:
        client.wait_until_ready(timeout=5.0)
        assert any(_names_itself(client)), "the daemon declares magician/<planner>/@v1/alive/<zid>"
        with Rogue(_rogue_peer_config(daemon.endpoint), planner=daemon.planner, tokens=False) as rogue:
            key = procedure_key(daemon.planner, "health")
            assert eventually(lambda: len(replies(client.zenoh_session, key, pack({}))) == 2)
            rogue.queries.clear()
            with caplog.at_level(logging.WARNING, logger="magician.client"):
                for _ in range(5):
                    assert client.health().planner == daemon.planner
            # The call returns at the planner's reply; the stray one may still be answering the last
            # query (on a loaded machine it had recorded 4 of 5 when the block closed its session).
            assert eventually(lambda: len(rogue.queries) == 5)
    assert len(rogue.queries) == 5
    assert len([r for r in caplog.records if rogue.zid in r.getMessage()]) <= 1


def test_client_warns_when_two_nodes_claim_the_planner_name(daemon, caplog):
    with PlannerClient(daemon.endpoint, planner=daemon.planner, timeout=5.0) as client:
        client.wait_until_ready(timeout=5.0)
        assert any(_names_itself(client)), "the daemon declares magician/<planner>/@v1/alive/<zid>"
        with caplog.at_level(logging.WARNING, logger="magician.client"):
            with Rogue(_rogue_peer_config(daemon.endpoint), planner=daemon.planner) as rogue:
                deadline = time.monotonic() + 5.0
                while not any(rogue.zid in r.getMessage() for r in caplog.records) and time.monotonic() < deadline:
                    time.sleep(0.05)
    assert any("2 Zenoh nodes" in r.getMessage() and rogue.zid in r.getMessage() for r in caplog.records)


def test_daemon_names_itself_in_an_owned_liveliness_token(daemon):
    """The daemon declares owned_alive_key(planner, its zid) next to the plain token (wiring: the lead)."""
    with PlannerClient(daemon.endpoint, planner=daemon.planner, timeout=5.0) as client:
        client.wait_until_ready(timeout=5.0)
        found = _names_itself(client)
        assert any(found), "the daemon declares magician/<planner>/@v1/alive/<zid>"
        assert sorted(found, key=str) == sorted([None, client.health().zenoh_id], key=str)  # plain and owned

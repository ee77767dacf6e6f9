"""The secure deployment (docs/deployment.md) with the real daemon on loopback: Zenoh's TLS with
mutual authentication and its access control, made by `cep-supervisor deploy`.

"X never reaches Y" is made exact with a barrier: after X, its sender sends something it may
(on the same link, which keeps its order), and the supervisor's answer to that reaches Y after
X would have. The receivers run in Zenoh's own thread (`indirect=False`), so that they see
that order. A subscription is known to the supervisor's router once a query its session
sent after it is answered (`declared`). Nothing waits on a bare sleep.

`CEP_TEST_ACL=0 pytest tests/test_secure.py` makes the deployment without access control:
the checks that access control makes then fail, and those of TLS still pass.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import stat
import subprocess
import time
from contextlib import ExitStack

import pytest

pytest.importorskip("cryptography", reason="the secure extra: pip install 'cep-supervisor[secure]'")

import zenoh  # noqa: E402
from cryptography import x509  # noqa: E402
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID  # noqa: E402
from test_daemon import batch_message  # noqa: E402
from test_resume import standby_takes_over  # noqa: E402
from zenoh_helpers import free_port, serve_command  # noqa: E402

from cep_supervisor.adapters.sim.scripted import hri_episode  # noqa: E402
from cep_supervisor.cli import main as cli_main  # noqa: E402
from cep_supervisor.service import protocol as P  # noqa: E402
from cep_supervisor.service.client import (  # noqa: E402
    SupervisorClient,
    SupervisorTimeout,
    SupervisorUnavailable,
)
from cep_supervisor.service.secure import (  # noqa: E402
    AgentSpec,
    CertificateAuthority,
    connect_config,
    make_deployment,
)
from cep_supervisor.service.transport import ZenohOptions  # noqa: E402

WAIT = 10.0
ACL = os.environ.get("CEP_TEST_ACL", "1") != "0"


def read_config(path) -> dict:
    """A config `deploy` wrote: JSON after `//` comment lines."""
    return json.loads("".join(x for x in path.read_text().splitlines() if not x.startswith("//")))


def open_dict(conf: dict) -> zenoh.Session:
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


class Inbox:
    """What subscribers receive, in the order their session received it (in Zenoh's thread:
    two subscribers of one session then keep the order of the link between them)."""

    def __init__(self):
        self.q: queue.Queue = queue.Queue()
        self.direct = zenoh.handlers.Callback(self, indirect=False)

    def __call__(self, sample: zenoh.Sample) -> None:
        self.q.put((str(sample.key_expr), sample.payload.to_bytes()))

    def next(self) -> tuple[str, bytes]:
        try:
            return self.q.get(timeout=WAIT)
        except queue.Empty:
            raise AssertionError(f"nothing came within {WAIT} s") from None


@pytest.fixture(scope="module")
def net(tmp_path_factory):
    """A deployment and the real daemon serving through it; `open_(name)` connects an agent
    (agent1 and agent3: every environment; agent2: environments 2 and 7 only)."""
    folder = tmp_path_factory.mktemp("dep")
    dep = make_deployment(
        folder, ["agent1", AgentSpec("agent2", envs=("2", "7"), groups=()), "agent3"],
        port=free_port(), acl=ACL,
    )  # fmt: skip
    cmd = serve_command("--id", "s1", "--log-level", "warning",
                        "--zenoh-config", str(dep.supervisor_config))  # fmt: skip
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    with ExitStack() as stack:

        def open_(name: str) -> zenoh.Session:
            deadline = time.monotonic() + 60
            while True:  # a client gives up at once while nothing listens yet
                try:
                    s = zenoh.open(zenoh.Config.from_file(str(dep.agent_configs[name])))
                    break
                except zenoh.ZError:
                    assert proc.poll() is None, proc.stderr.read()
                    assert time.monotonic() < deadline
                    time.sleep(0.2)
            stack.callback(s.close)
            return s

        SupervisorClient(session=open_("agent3")).wait_for_supervisor(timeout=30)
        try:
            yield dep, open_
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=30)


def declared(session: zenoh.Session) -> None:
    """Wait until what the session declared has reached the supervisor's router: a query
    sent after it on the same link is answered."""
    assert SupervisorClient(session=session).status(timeout=WAIT)


def sup_client(net, name: str) -> SupervisorClient:
    dep, open_ = net
    return SupervisorClient(session=open_(name))


# --------------------------------------------------------------------------- what agents may
def test_an_agent_uses_the_supervisor_through_the_deployment(net):
    dep, _ = net
    with SupervisorClient(options=ZenohOptions(config_file=str(dep.agent_configs["agent1"]))) as c:
        assert c.wait_for_supervisor(timeout=WAIT) == ["s1"]
        episode = hri_episode("wrong-way", env=0)[:10]
        assert [c.evaluate(m, timeout=WAIT)["seq"] for m in episode] == list(range(10))
        streamed = hri_episode("cooperative-left", env=1)[:10]
        c.watch(1)
        time.sleep(0.3)
        for m in streamed:
            c.publish(m)
        assert [c.feedback(1, m["seq"], timeout=WAIT)["seq"] for m in streamed] == list(range(10))
        batch = batch_message([hri_episode("wrong-way", env=e)[0] for e in (50, 51)], [50, 51])
        fb = c.evaluate_batch("g", batch, timeout=WAIT)
        assert P.decode_native(fb["seq"]).tolist() == [0, 0]
        (status,) = c.status()
        assert status["id"] == "s1"


def test_a_confined_agent_stays_in_its_environments(net):
    c2, c3 = sup_client(net, "agent2"), sup_client(net, "agent3")
    assert c2.evaluate(hri_episode("wrong-way", env=2)[0], timeout=WAIT)["env"] == 2
    with pytest.raises(SupervisorUnavailable):  # denied: no supervisor takes it
        c2.evaluate(hri_episode("wrong-way", env=3)[0], timeout=1.0)
    (before,) = c3.status()
    batch = batch_message([hri_episode("wrong-way", env=e)[0] for e in (60, 61)], [60, 61])
    c2.put("cep/batch/g/state", P.pack(batch))  # no batch group for a confined agent
    c2.put("cep/3/state", P.pack(hri_episode("wrong-way", env=3)[0]))  # nor env 3
    c2.publish(hri_episode("wrong-way", env=2)[1])  # the barrier, on the same link
    c2.feedback(2, 1, timeout=WAIT)
    (after,) = c3.status()
    assert after["samples_in"] == before["samples_in"] + 1


# --------------------------------------------------------------------------- who may not
def test_a_session_without_a_certificate_cannot_connect(net, tmp_path):
    dep, _ = net
    port = dep.endpoint.rsplit(":", 1)[1]
    plain = read_config(dep.agent_configs["agent1"])
    plain["connect"]["endpoints"] = [f"tcp/127.0.0.1:{port}"]
    del plain["transport"]
    with pytest.raises(zenoh.ZError):  # a client gives up when its one endpoint refuses it
        open_dict(plain)
    plain["mode"] = "peer"  # a peer opens anyway, alone: it never reaches the supervisor
    with open_dict(plain) as s:
        assert list(s.info.routers_zid()) == [] and list(s.info.peers_zid()) == []
        assert [r.ok for r in s.liveliness().get("cep/@supervisor/*", timeout=1.0) if r.ok] == []
        seen = Inbox()
        s.declare_subscriber("cep/**", seen.direct)
        s.put("cep/0/feedback", P.pack({"v": 1, "env": 0, "seq": 0, "reward": 1000.0}))
    nameless = read_config(dep.agent_configs["agent1"])
    tls = nameless["transport"]["link"]["tls"]
    del tls["connect_private_key"], tls["connect_certificate"]
    tls["enable_mtls"] = False  # it trusts the supervisor's authority, but is nobody
    with pytest.raises(zenoh.ZError):
        open_dict(nameless)
    other = make_deployment(tmp_path / "other", ["agent1"], port=free_port())
    stranger = read_config(other.agent_configs["agent1"])
    stranger["connect"]["endpoints"] = [dep.endpoint]
    stranger["transport"]["link"]["tls"]["root_ca_certificate"] = str(dep.ca_cert)
    with pytest.raises(zenoh.ZError):  # another authority's certificate is refused
        open_dict(stranger)


@pytest.mark.parametrize("kind", ["feedback", "errors", "batch"])
def test_an_agent_cannot_spoof_answers(net, kind):
    """agent1 puts a forged answer, then a state whose genuine answer goes to the same key:
    agent3, subscribed to it, gets the genuine answer first and the forgery never."""
    _, open_ = net
    attacker, victim = open_("agent1"), open_("agent3")
    key = {"feedback": "cep/7/feedback", "errors": "cep/7/errors",
           "batch": "cep/batch/h/feedback"}[kind]  # fmt: skip
    inbox = Inbox()
    victim.declare_subscriber(key, inbox.direct)
    declared(victim)
    attacker.put(key, b"forged")
    state = dict(hri_episode("wrong-way", env=7)[0], seq=100 + len(kind))
    if kind == "errors":
        state = dict(state, step="x")
    if kind == "batch":
        batch = batch_message([hri_episode("wrong-way", env=e)[0] for e in (70, 71)], [70, 71])
        attacker.put("cep/batch/h/state", P.pack(batch))
    else:
        attacker.put("cep/7/state", P.pack(state))
    got_key, payload = inbox.next()
    assert got_key == key and payload != b"forged"
    assert P.unpack(payload)["v"] == 1
    assert inbox.q.empty()


def test_an_agent_cannot_pose_as_a_supervisor(net):
    """agent1's liveliness token and evaluate queryable reach nobody."""
    _, open_ = net
    attacker = open_("agent1")
    asked = []
    token = attacker.liveliness().declare_token("cep/@supervisor/fake")
    fake = attacker.declare_queryable(
        "cep/*/evaluate", lambda q: (asked.append(1), q.reply(q.key_expr, b"FAKE"))
    )
    c1 = SupervisorClient(session=attacker)
    c1.publish(hri_episode("wrong-way", env=8)[0])  # after its declarations, on its link
    c1.feedback(8, 0, timeout=WAIT)
    victim = open_("agent3")
    tokens = [str(r.ok.key_expr) for r in victim.liveliness().get("cep/@supervisor/*",
              timeout=WAIT) if r.ok]  # fmt: skip
    assert tokens == ["cep/@supervisor/s1"]
    state = hri_episode("wrong-way", env=9)[0]
    replies = [
        r.ok.payload.to_bytes() if r.ok else r.err.payload.to_bytes()
        for r in victim.get("cep/9/evaluate", payload=P.pack(state), timeout=WAIT,
                            target=zenoh.QueryTarget.ALL,
                            consolidation=zenoh.ConsolidationMode.NONE)
    ]  # fmt: skip
    assert len(replies) == 1 and P.unpack(replies[0])["env"] == 9
    assert asked == []
    fake.undeclare()
    token.undeclare()


@pytest.mark.parametrize("subscribed", ["cep/*/state", "cep/**", "cep/batch/*/state"])
def test_an_agent_cannot_read_states(net, subscribed):
    """agent3 subscribes to others' states; agent1 sends states, then one whose feedback a
    second session of agent3 waits for. Once it has come, a status round trip of the first
    session shows what reached it before: none of the states."""
    _, open_ = net
    sender, snoop, barrier = open_("agent1"), open_("agent3"), open_("agent3")
    env = 20 + len(subscribed)  # (one per case: each starts at seq 0)
    seen, answer = Inbox(), Inbox()
    snoop.declare_subscriber(subscribed, seen.direct)
    barrier.declare_subscriber(f"cep/{env}/feedback", answer.direct)
    declared(snoop)
    declared(barrier)
    batch = batch_message([hri_episode("wrong-way", env=e)[0] for e in (80, 81)], [80, 81])
    sender.put("cep/batch/k/state", P.pack(batch))
    sender.put(f"cep/{env}/state", P.pack(hri_episode("wrong-way", env=env)[0]))
    assert answer.next()[0] == f"cep/{env}/feedback"  # the states went out before it
    declared(snoop)  # and what went to the snoop before its status reply has come
    keys = []
    while not seen.q.empty():
        keys.append(seen.q.get()[0])
    assert not [k for k in keys if k.endswith("/state")], keys


def test_an_identity_the_access_control_does_not_name_gets_nothing(net):
    dep, _ = net
    ca = CertificateAuthority.load(dep.ca_cert, dep.ca_key)
    who = ca.issue(dep.folder, "intruder")
    with open_dict(connect_config(who, dep.ca_cert, [dep.endpoint])) as s:
        c = SupervisorClient(session=s)
        with pytest.raises(SupervisorUnavailable):
            c.evaluate(hri_episode("wrong-way", env=12)[0], timeout=1.0)
        assert c.supervisors(timeout=1.0) == []


# --------------------------------------------------------------------------- a standby
def test_a_standby_behind_the_deployment_s_router_takes_over(tmp_path):
    """The deployment's router (`supervisor.json5`) opened apart from the daemons (in the
    test's process), the daemon and its standby its clients (`supervisor-connect.json5`):
    the access control lets the standby watch the active daemon's token, so that it takes
    over after a `kill -9` (where the daemon is the router, the agents' router dies with
    it)."""
    dep = make_deployment(tmp_path / "dep", ["agent1"], host="127.0.0.1", port=free_port(),
                          acl=ACL)  # fmt: skip
    behind = ["--zenoh-config", str(dep.supervisor_connect_config)]
    with open_dict(read_config(dep.supervisor_config)):
        standby_takes_over(
            tmp_path,
            lambda: SupervisorClient(
                options=ZenohOptions(config_file=str(dep.agent_configs["agent1"]))
            ),
            behind,
            behind,
        )


# --------------------------------------------------------------------------- the files
def test_the_files_of_a_deployment(tmp_path):
    dep = make_deployment(tmp_path, ["agent1", AgentSpec("arm", envs=("3",), groups=())])
    ca = x509.load_pem_x509_certificate(dep.ca_cert.read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for ident, server in [(dep.supervisor, True), (dep.agents["agent1"], False),
                          (dep.agents["arm"], False)]:  # fmt: skip
        cert = x509.load_pem_x509_certificate(ident.cert.read_bytes())
        cert.verify_directly_issued_by(ca)
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == ident.name
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert (ExtendedKeyUsageOID.SERVER_AUTH in eku) == server
        assert stat.S_IMODE(ident.key.stat().st_mode) == 0o600
    names = x509.load_pem_x509_certificate(dep.supervisor.cert.read_bytes()).extensions
    names = names.get_extension_for_class(x509.SubjectAlternativeName).value
    assert names.get_values_for_type(x509.DNSName) == ["localhost"]
    assert [str(a) for a in names.get_values_for_type(x509.IPAddress)] == ["127.0.0.1", "::1"]
    assert stat.S_IMODE(dep.ca_key.stat().st_mode) == 0o600
    sup = read_config(dep.supervisor_config)
    assert sup["mode"] == "router" and sup["transport"]["link"]["protocols"] == ["tls"]
    assert sup["access_control"]["default_permission"] == "deny"
    rules = {r["id"]: r for r in sup["access_control"]["rules"]}
    arm = next(p for p in sup["access_control"]["policies"] if "arm" in json.dumps(
        [s for s in sup["access_control"]["subjects"] if s["id"] in p["subjects"]]))  # fmt: skip
    arm_keys = {k for rule in arm["rules"] for k in rules[rule]["key_exprs"]
                if rules[rule]["flows"] == ["ingress"]}  # fmt: skip
    assert "cep/3/state" in arm_keys and not any("batch" in k for k in arm_keys)


def test_the_deployment_s_router_waits_for_a_full_link_as_the_daemon_does(tmp_path):
    """The router `deploy` writes drops an answer for a subscriber whose link stays full
    after the daemon's 50 ms, not Zenoh's 1 ms, and Zenoh reads its config so."""
    dep = make_deployment(tmp_path, ["agent1"])
    conf = zenoh.Config.from_file(str(dep.supervisor_config))
    key = "transport/link/tx/queue/congestion_control/drop/wait_before_drop"
    assert json.loads(conf.get_json(key)) == 50_000
    assert read_config(dep.supervisor_config)["transport"]["link"]["protocols"] == ["tls"]


@pytest.mark.parametrize(
    "agents, message",
    [
        ([], "at least one agent"),
        (["a", "a"], "unique"),
        (["cep-supervisor"], "supervisor's identity"),
        ([AgentSpec("a", envs=("1/2",))], "env of agent 'a'"),
        ([AgentSpec("a", envs=("2",), groups=("g",))], "cannot have batch groups"),
        (["a/b"], "cannot name its files"),
    ],
)
def test_a_bad_deployment_says_what_is_wrong(tmp_path, agents, message):
    with pytest.raises(ValueError, match=message):
        make_deployment(tmp_path, agents)


def test_the_deploy_command(tmp_path, capsys):
    code = cli_main(["deploy", str(tmp_path / "d"), "--agent", "robot", "--agent", "arm:3,4",
                     "--agent", "sim:*:left", "--port", "7999"])  # fmt: skip
    out = capsys.readouterr().out
    assert code == 0
    assert "tls/localhost:7999" in out and "agent arm (environments 3,4, no batch groups)" in out
    acl = read_config(tmp_path / "d" / "supervisor.json5")["access_control"]
    keys = {k for r in acl["rules"] for k in r["key_exprs"]}
    assert {"cep/3/state", "cep/4/state", "cep/batch/left/state"} <= keys
    assert cli_main(["deploy", str(tmp_path / "e"), "--agent", "arm:3:left"]) == 2
    assert "cannot have batch groups" in capsys.readouterr().err


@pytest.mark.parametrize(
    "agents, clash",
    [
        (["supervisor"], "supervisor.json5"),
        (["supervisor-connect"], "supervisor-connect.json5"),
        (["cep-supervisor-key"], "cep-supervisor-key.pem"),
        (["a", "a-key"], "a-key.pem"),
        (["a-key", "a"], "a-key.pem"),
        (["Robot", "robot"], "robot.pem"),
        (["ca"], "ca.pem"),
        (["ca-key"], "ca-key.pem"),
        (["supervisor", "cep-supervisor-key"], "supervisor.json5"),
    ],
)
def test_identities_whose_files_would_collide_are_refused(tmp_path, agents, clash):
    """Every identity's files go into one folder: a name whose file is another's (the
    supervisor's configs or key, the authority's, another agent's key) is refused, and
    nothing is written."""
    with pytest.raises(ValueError, match=f"its file {clash} is also"):
        make_deployment(tmp_path / "d", agents)
    assert not (tmp_path / "d").exists()


def _serve(dep) -> subprocess.Popen:
    cmd = serve_command("--id", "s9", "--log-level", "warning",
                        "--zenoh-config", str(dep.supervisor_config))  # fmt: skip
    return subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)


def _agent_evaluates(config, proc, env: int, wait: float = 30.0) -> bool:
    """Whether the agent of `config` gets its state answered (False: it sees no supervisor
    within `wait` seconds, or nobody answers)."""
    deadline = time.monotonic() + 60
    while True:  # a client gives up at once while nothing listens yet
        try:
            session = zenoh.open(zenoh.Config.from_file(str(config)))
            break
        except zenoh.ZError:
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline
            time.sleep(0.2)
    with session, SupervisorClient(session=session) as c:
        try:
            c.wait_for_supervisor(timeout=wait)  # (a revoked agent sees no supervisor)
        except SupervisorTimeout:
            return False
        try:
            return c.evaluate(hri_episode("wrong-way", env=env)[0], timeout=WAIT)["env"] == env
        except SupervisorUnavailable:
            return False


def _stop(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 0


@pytest.mark.skipif(not ACL, reason="revoking an agent is the access control's work")
def test_deploy_with_the_existing_authority_adds_and_revokes_agents(tmp_path, capsys):
    """`deploy --ca --ca-key` issues more identities from the deployment's authority: the
    identities it already signed keep their files (and keep working), a new agent is let
    in, and one left out is shut out by the access control."""
    folder, port = tmp_path / "dep", str(free_port())
    assert cli_main(["deploy", str(folder), "--agent", "robot1", "--port", port]) == 0
    before = {p.name: p.read_bytes() for p in folder.glob("*.pem")}
    ca = ["--ca", str(folder / "ca.pem"), "--ca-key", str(folder / "ca-key.pem")]
    capsys.readouterr()
    assert cli_main(["deploy", str(folder), "--agent", "robot1", "--agent", "robot2",
                     "--port", port, *ca]) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert "issued: robot2; kept as they were: cep-supervisor, robot1" in out
    for name, data in before.items():  # nothing of the first deployment was rewritten
        assert (folder / name).read_bytes() == data, name
    ca_cert = x509.load_pem_x509_certificate((folder / "ca.pem").read_bytes())
    x509.load_pem_x509_certificate((folder / "robot2.pem").read_bytes()).verify_directly_issued_by(
        ca_cert
    )
    authority = CertificateAuthority.load(folder / "ca.pem", folder / "ca-key.pem")
    dep = make_deployment(folder, ["robot1", "robot2"], port=int(port), ca=authority)
    assert dep.issued == []
    proc = _serve(dep)
    try:
        assert _agent_evaluates(dep.agent_configs["robot1"], proc, 1)
        assert _agent_evaluates(dep.agent_configs["robot2"], proc, 2)
    finally:
        _stop(proc)
    assert cli_main(["deploy", str(folder), "--agent", "robot2", "--port", port, *ca]) == 0
    proc = _serve(dep)
    try:
        assert _agent_evaluates(dep.agent_configs["robot2"], proc, 3)
        assert not _agent_evaluates(dep.agent_configs["robot1"], proc, 4, wait=2.0)  # revoked
    finally:
        _stop(proc)
    assert cli_main(["deploy", str(folder), "--ca", str(folder / "ca.pem")]) == 2
    assert "--ca and --ca-key go together" in capsys.readouterr().err


def test_deploy_writes_files_of_its_own_and_follows_no_link(tmp_path):
    """A folder prepared by someone else: a certificate path that is a symbolic link to
    another file, a key path that is a world-readable file of theirs (a hard link to one
    they keep). deploy writes neither through: the link's target and their file stay as they
    were, and both paths are new files (the key owner-only)."""
    folder, victim, theirs = tmp_path / "d", tmp_path / "victim.txt", tmp_path / "theirs.txt"
    folder.mkdir()
    victim.write_text("not yours\n")
    theirs.write_text("theirs\n")
    theirs.chmod(0o644)
    (folder / "robot.pem").symlink_to(victim)
    key = folder / "robot-key.pem"
    os.link(theirs, key)
    assert cli_main(["deploy", str(folder), "--agent", "robot", "--port", str(free_port())]) == 0
    assert victim.read_text() == "not yours\n" and theirs.read_text() == "theirs\n"
    assert not (folder / "robot.pem").is_symlink()
    x509.load_pem_x509_certificate((folder / "robot.pem").read_bytes())
    assert stat.S_IMODE(key.stat().st_mode) == 0o600 and key.stat().st_nlink == 1
    assert b"PRIVATE KEY" in key.read_bytes()


def test_deploy_refuses_to_replace_an_authority_unless_forced(tmp_path, capsys):
    folder, port = tmp_path / "d", str(free_port())
    assert cli_main(["deploy", str(folder), "--port", port]) == 0
    first = (folder / "ca.pem").read_bytes()
    capsys.readouterr()
    assert cli_main(["deploy", str(folder), "--port", port]) == 2
    err = capsys.readouterr().err
    assert "holds a certificate authority already" in err and "--force" in err
    assert (folder / "ca.pem").read_bytes() == first
    assert cli_main(["deploy", str(folder), "--port", port, "--force"]) == 0
    assert (folder / "ca.pem").read_bytes() != first

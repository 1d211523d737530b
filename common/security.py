"""Zenoh's own security wired to HPPG's roles: TLS (optionally mTLS), user/password and ACL rules per key.

``launch.py router --secure DIR`` calls :func:`make_secure_dir`: a CA, the router's certificate, one user and
password per role (and per labeller), the router's zenoh JSON5 config (TLS listen, credentials dictionary,
``access_control``) and one client JSON5 per user. Services then connect with
``--set transport.zenoh_config=DIR/<user>.json5 --set transport.user=<user>
--set transport.password_file=DIR/<user>.password`` (docs/security.md).

Roles get least privilege (rules below, built from :class:`common.wire.Keys`, so no key is spelled here):
only the learner replies on ``weights/policy/**`` and publishes ``stats/learner/**``; only the reward service
does so for reward weights; only the preference service publishes ``prefs``; a labeller may ask
``pairs/next/<its user>`` and ``labels/<its user>`` and read stats and presence, nothing more.
"""
from __future__ import annotations

import ipaddress
import json
import os
import secrets
import shutil
import subprocess
from pathlib import Path

from common.wire import Keys, check_id

SERVICE_ROLES = ("actor", "learner", "reward", "preference", "observer")
ROLES = SERVICE_ROLES + ("labeller",)
# zenoh 1.x ACL message kinds (reference/zenoh-notes.md §1.6)
PUB, SUB = ["put", "delete"], ["declare_subscriber"]
QUERY, SERVE = ["query"], ["declare_queryable"]
TOKEN, WATCH = ["liveliness_token"], ["liveliness_query", "declare_liveliness_subscriber"]


def _publish(*keys):    # a writer: its puts in; subscriber declarations out (write-side filtering needs them)
    return [(PUB, ["ingress"], keys), (SUB, ["egress"], keys)]


def _subscribe(*keys):  # a reader: its subscriber declared in, the puts out to it
    return [(SUB, ["ingress"], keys), (PUB, ["egress"], keys)]


def _ask(*keys):        # a querier: its queries in, replies out, queryable declarations out
    return [(QUERY, ["ingress"], keys), (["reply"], ["egress"], keys), (SERVE, ["egress"], keys)]


def _serve(*keys):      # a queryable: declared in, queries out to it, its replies in
    return [(SERVE, ["ingress"], keys), (QUERY, ["egress"], keys), (["reply"], ["ingress"], keys)]


def _present(keys: Keys, service: str, node: str = ""):   # its own token and stats; everyone's presence, stats
    own_alive = keys.alive(service, node) if node else keys.alive_of(service)
    own_stats = keys.stats(service, node) if node else keys.stats_of(service)
    return [(TOKEN, ["ingress"], [own_alive]), (WATCH, ["ingress"], [keys.alive_all()]),
            (TOKEN, ["egress"], [keys.alive_all()]), *_publish(own_stats), *_subscribe(keys.stats_all())]


def role_rules(keys: Keys, role: str, labeller: str = "") -> list[tuple[list[str], list[str], list[str]]]:
    """(messages, flows, key expressions) that ``role`` is allowed; everything else is denied."""
    policy, reward = keys.weights("policy"), keys.weights("reward")
    policy_latest, reward_latest = keys.weights_latest("policy"), keys.weights_latest("reward")
    if role == "actor":
        return [*_publish(keys.traj_all(), keys.segments_all()), *_subscribe(policy), *_ask(policy_latest),
                *_present(keys, "actor")]
    if role == "learner":
        return [*_subscribe(keys.traj_all(), reward), *_publish(policy), *_serve(policy_latest),
                *_ask(reward_latest), *_present(keys, "learner")]
    if role == "reward":
        return [*_subscribe(keys.prefs()), *_ask(keys.prefs_since_all()), *_publish(reward), *_serve(reward_latest),
                *_present(keys, "reward")]
    if role == "preference":
        return [*_subscribe(keys.segments_all(), reward), *_ask(reward_latest), *_publish(keys.prefs()),
                *_serve(keys.pairs_next_all(), keys.labels_all(), keys.prefs_since_all()),
                *_present(keys, "preference")]
    if role == "labeller":
        return [*_ask(keys.pairs_next(labeller), keys.labels(labeller)), *_present(keys, "label", check_id(labeller))]
    if role == "observer":
        return [(WATCH, ["ingress"], [keys.alive_all()]), (TOKEN, ["egress"], [keys.alive_all()]),
                *_subscribe(keys.stats_all())]
    raise ValueError(f"unknown role {role!r}; one of {ROLES}")


def access_control(run: str, users: dict[str, str]) -> dict:
    """Zenoh's ``access_control`` section: deny by default, each user (``users``: user -> role) its role's rules."""
    keys = Keys(run)
    rules, subjects, policies = [], [], []
    for user, role in sorted(users.items()):
        ids = []
        for n, (messages, flows, key_exprs) in enumerate(role_rules(keys, role, labeller=user)):
            ids.append(f"{user}-{n}")
            rules.append({"id": ids[-1], "messages": list(messages), "flows": list(flows), "permission": "allow",
                          "key_exprs": list(key_exprs)})
        subjects.append({"id": f"user-{user}", "usernames": [user]})
        policies.append({"rules": ids, "subjects": [f"user-{user}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# ---------------------------------------------------------------- files of a secure run

def _openssl(*args: str, cwd: Path) -> None:
    if shutil.which("openssl") is None:
        raise RuntimeError("launch.py router --secure needs the openssl command to make certificates")
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def _private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def _cert(out: Path, name: str, cn: str, sans: list[str] = ()) -> None:
    """``name``.key (0600) and ``name``.pem signed by the CA in ``out``."""
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-keyout", f"{name}.key",
             "-out", f"{name}.csr",
             "-subj", f"/CN={cn}", cwd=out)
    ext = out / f"{name}.ext"
    ext.write_text("basicConstraints=CA:FALSE\n" + (f"subjectAltName={','.join(sans)}\n" if sans else ""))
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
             "-out", f"{name}.pem", "-days", "365", "-sha256", "-extfile", ext.name, cwd=out)
    os.chmod(out / f"{name}.key", 0o600)
    (out / f"{name}.csr").unlink()
    ext.unlink()


def _san(host: str) -> str:
    try:
        ipaddress.ip_address(host)
        return f"IP:{host}"
    except ValueError:
        return f"DNS:{host}"


def make_secure_dir(out: str | Path, run: str, hosts: list[str], listen: list[str], labellers: list[str],
                    mtls: bool = False) -> Path:
    """Create CA, certificates, credentials and zenoh JSON5 configs for one run in ``out``; returns
    ``out/router.json5``. ``hosts``: names/addresses clients use for the router (its certificate's SANs)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    users = {role: role for role in SERVICE_ROLES}
    users.update({check_id(name): "labeller" for name in labellers})
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-keyout",
             "ca.key", "-out", "ca.pem", "-days", "365",
             "-subj", f"/CN=hppg-{run}-ca", cwd=out)
    os.chmod(out / "ca.key", 0o600)
    _cert(out, "router", "hppg-router", [_san(h) for h in dict.fromkeys(["localhost", "127.0.0.1", *hosts])])
    passwords = {user: secrets.token_urlsafe(18) for user in users}
    _private(out / "users.txt", "".join(f"{u}:{p}\n" for u, p in passwords.items()))
    tls = {"root_ca_certificate": str(out / "ca.pem"), "enable_mtls": mtls}
    router = {"mode": "router", "listen": {"endpoints": list(listen)},
              "transport": {"link": {"tls": {**tls, "listen_certificate": str(out / "router.pem"),
                                             "listen_private_key": str(out / "router.key")}},
                            "auth": {"usrpwd": {"dictionary_file": str(out / "users.txt")}}},
              "access_control": access_control(run, users)}
    (out / "router.json5").write_text(json.dumps(router, indent=1))
    for user, password in passwords.items():
        _private(out / f"{user}.password", password + "\n")
        client_tls = dict(tls)
        if mtls:
            _cert(out, user, user)
            client_tls.update(connect_certificate=str(out / f"{user}.pem"),
                              connect_private_key=str(out / f"{user}.key"))
        (out / f"{user}.json5").write_text(json.dumps({"transport": {"link": {"tls": client_tls}}}, indent=1))
    return out / "router.json5"


def client_settings(secure_dir: str | Path, user: str) -> list[str]:
    """The ``--set`` arguments that connect as ``user`` with the files of :func:`make_secure_dir`."""
    d = Path(secure_dir)
    return ["--set", f"transport.zenoh_config={d / f'{user}.json5'}", "--set", f"transport.user={user}",
            "--set", f"transport.password_file={d / f'{user}.password'}"]

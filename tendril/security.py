"""Secure mode (docs/security.md): TLS with mutual authentication, a user and password per
agent, and Zenoh's access control, all Zenoh's own, set up from one folder per machine
(`python -m tendril.security init --out secure --router lab-pc --host wigglebox=wiggle`)."""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import os
import secrets
import socket
import ssl
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from tendril import config, keys

OPERATOR = "operator"
"""The identity of the launcher and the network tools, and the only one that may stop the arm
or change its parameters (`tendril set`)."""
ROLES: dict[str, tuple[keys.Key, ...]] = {
    "sim": (keys.CLOCK, keys.MOTOR_STATE, keys.SENSOR_PROXIMITY, keys.SIM_TRUTH),
    "twin": (keys.SIM_TRUTH,),
    "dynamixel": (keys.MOTOR_STATE,),
    "proximity": (keys.SENSOR_PROXIMITY,),
    "circumnutation": (keys.BEND_CMD, keys.PHASE, keys.PARAM_CHANGED),
    "bend": (keys.pull("bend"),),
    "resist": (keys.pull("resist"),),
    "knowledge": (keys.KNOWLEDGE_RECORD,),
    "reach": (keys.BEND_CMD, keys.RESIST_MODE, keys.PHASE, keys.EPISODE_RESULT,
              keys.PARAM_CHANGED),
    "arbiter": (keys.MOTOR_GOAL, keys.PARAM_CHANGED),
    "rerun_bridge": (),
    OPERATOR: (keys.ESTOP, keys.SIM_DISTURB, keys.PARAM_SET),
}
"""The keys each built-in identity may put (besides its own `log/` and `tick/`). Any other
identity is a remote behaviour: it may put only `pull/<its name>`."""
QUERYABLES: dict[str, tuple[keys.Key, ...]] = {
    "knowledge": (keys.KNOWLEDGE_BEST, keys.KNOWLEDGE_HISTORY),
}
"""The queryables each identity may declare and reply on, besides its `agents/<name>/info`
and `agents/<name>/join`."""
READS = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query"]
DELIVERS = [*READS, "put", "delete", "reply", "declare_queryable", "liveliness_token"]
CA_FILE, CERT_FILE, KEY_FILE, CREDENTIALS_FILE = "ca.pem", "cert.pem", "key.pem", "credentials.txt"
CA_KEY_FILE = "ca.key"
LOCAL_NAMES = ("localhost", "127.0.0.1", "::1")
"""Names in the router's certificate besides its host, so that its own agents connect to it
on the loopback with the name verified."""
CERT_DAYS = 825
CA_DAYS = 3650


class SecurityError(ValueError):
    """Secure mode cannot be set up; the message names the file and what to run."""


@dataclass(frozen=True)
class Identity:
    """What one process presents to the router: its machine's certificate and its password."""

    user: str
    password: str
    folder: Path
    """The machine's folder written by `init` (ca.pem, cert.pem, key.pem, credentials.txt)."""

    def file(self, name: str) -> str:
        return str(self.folder / name)


def credentials(path: Path) -> dict[str, str]:
    """user -> password of a `credentials.txt` (Zenoh's usrpwd dictionary: `user:password`)."""
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise SecurityError(f"{path} does not exist: copy this machine's folder written by "
                            f"`python -m tendril.security init --out DIR` there") from None
    pairs = (line.split(":", 1) for line in lines if line.strip())
    return {user: password for user, password in pairs}


def identity(security: config.Security, user: str) -> Identity:
    """The identity `user` presents, from the machine folder `security.dir`."""
    folder = Path(security.dir).expanduser()
    for name in (CA_FILE, CERT_FILE, KEY_FILE, CREDENTIALS_FILE):
        if not (folder / name).is_file():
            raise SecurityError(f"secure mode: {folder / name} is missing; write this machine's "
                                f"folder with `python -m tendril.security init --out DIR` and set "
                                f"security.dir to it")
    password = credentials(folder / CREDENTIALS_FILE).get(user)
    if password is None:
        raise SecurityError(f"secure mode: no password for '{user}' in "
                            f"{folder / CREDENTIALS_FILE}; add the identity with `python -m "
                            f"tendril.security init --out DIR --host HOST={user}` (the same DIR) "
                            f"and copy the machine's folder again")
    return Identity(user, password, folder)


def puts(user: str) -> list[keys.Key]:
    """The keys identity `user` may put: its role's (ROLES), or a remote behaviour's pull;
    its log and its TickDone."""
    return [*ROLES.get(user, (keys.pull(user),)), keys.log(user), keys.tick_done(user)]


def acl(arm: str, users: Sequence[str]) -> dict:
    """Zenoh's `access_control` for the router: deny by default; every identity may read the
    arm and be delivered to; each may put, declare liveliness tokens and reply only as its
    role allows (ROLES, QUERYABLES)."""
    root = keys.prefix(arm)
    rules = [
        {"id": "read", "permission": "allow", "flows": ["ingress"], "messages": READS,
         "key_exprs": [f"{root}/**"]},
        {"id": "deliver", "permission": "allow", "flows": ["egress"], "messages": DELIVERS,
         "key_exprs": [f"{root}/**"]},
    ]
    subjects = [{"id": "everyone", "usernames": list(users)}]
    policies = [{"id": "everyone", "rules": ["read", "deliver"], "subjects": ["everyone"]}]
    for user in users:
        writes = puts(user)
        tokens = [keys.agent(user), *(keys.publisher_token(user, k) for k in writes)]
        answers = [keys.agent_info(user), keys.agent_join(user), *QUERYABLES.get(user, ())]
        rules += [
            {"id": f"put {user}", "permission": "allow", "flows": ["ingress"],
             "messages": ["put"], "key_exprs": [k.on(arm) for k in writes]},
            {"id": f"tokens {user}", "permission": "allow", "flows": ["ingress"],
             "messages": ["liveliness_token"], "key_exprs": [f"{root}/{t}" for t in tokens]},
            {"id": f"answer {user}", "permission": "allow", "flows": ["ingress"],
             "messages": ["declare_queryable", "reply"], "key_exprs": [k.on(arm) for k in answers]},
        ]
        subjects.append({"id": user, "usernames": [user]})
        policies.append({"id": user, "subjects": [user],
                         "rules": [f"put {user}", f"tokens {user}", f"answer {user}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def put_limit(arm: str, users: Sequence[str], max_put_hz: float) -> list[dict]:
    """Zenoh's `downsampling` for the router: at its ingress, of each session, at most
    `max_put_hz` puts a second on each key an identity may put (`puts`); Zenoh drops the
    rest there, before any agent hears them (docs/security.md, Denial of service). Each
    session, each key, keeps its own clock: one agent's flood costs no other its puts."""
    exprs = sorted({k.on(arm) for user in users for k in puts(user)})
    return [{"id": "max_put_hz", "flows": ["ingress"], "messages": ["put", "delete"],
             "rules": [{"key_expr": expr, "freq": max_put_hz} for expr in exprs]}]


def diagnose(endpoint: str, me: Identity) -> str:
    """Why a secure session to `endpoint` could not open. Zenoh says only "timeout" whatever
    the cause, so this tries a TLS handshake with the same files: it tells an unreachable
    router, a router certificate this machine's CA did not sign (or that does not name the
    host), and this machine's certificate refused by the router; past a good handshake, the
    router refused the user or password (or its ACL file is wrong: see its output)."""
    host, _, port = endpoint.split("/", 1)[-1].rpartition(":")
    host = host.strip("[]")
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    ctx.load_verify_locations(me.file(CA_FILE))
    ctx.load_cert_chain(me.file(CERT_FILE), me.file(KEY_FILE))
    try:
        with socket.create_connection((host, int(port)), timeout=2.0) as raw, \
                ctx.wrap_socket(raw, server_hostname=host) as link:
            link.settimeout(0.5)
            link.recv(1)
    except ssl.SSLCertVerificationError as e:
        return (f"the router's certificate is not valid here ({e.verify_message}): it is not "
                f"signed by {me.file(CA_FILE)}, or does not name '{host}' (init "
                f"--router-address). Copy this machine's folder from the router's `init` folder")
    except ssl.SSLError as e:
        return (f"the router refused this machine's certificate {me.file(CERT_FILE)} "
                f"({e.reason}): it is not signed by the router's CA. Copy this machine's folder "
                f"from the router's `init` folder")
    except TimeoutError:
        pass  # handshake done, not refused: TLS is fine
    except OSError as e:
        return f"no router answers there ({e.strerror or e}). Is `python launch.py --secure` " \
               f"running there, listening on that endpoint (--listen)?"
    return (f"TLS is accepted, so the router refused the user '{me.user}' or its password "
            f"(Zenoh does not say which): check that {me.file(CREDENTIALS_FILE)} has the "
            f"router's line for '{me.user}'")


# -- the `init` command ---------------------------------------------------------------


def _write(path: Path, data: bytes, private: bool = False) -> None:
    """Write `path`; a private file (key, password) is created 0600, never readable by others."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600 if private else 0o644)


def _name_check(name: str, what: str) -> str:
    if not name or any(c in name for c in "/*?#$:= ,"):
        raise SecurityError(f"{what} '{name}': use letters, digits, '-', '_' or '.'")
    return name


def _certificate_authority(out: Path):
    """The CA of `out`: loaded when it exists, else created."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    if (out / CA_KEY_FILE).exists():
        key = serialization.load_pem_private_key((out / CA_KEY_FILE).read_bytes(), None)
        return key, x509.load_pem_x509_certificate((out / CA_FILE).read_bytes())
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"tendril CA {out.name}")])
    now = datetime.datetime.now(datetime.UTC)
    usage = x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                          content_commitment=False, key_encipherment=False,
                          data_encipherment=False, key_agreement=False, encipher_only=False,
                          decipher_only=False)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=CA_DAYS))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(usage, critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                           critical=False)
            .sign(key, hashes.SHA256()))
    _write(out / CA_KEY_FILE, _pem_key(key), private=True)
    _write(out / CA_FILE, cert.public_bytes(serialization.Encoding.PEM))
    return key, cert


def _pem_key(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _host_certificate(ca, host: str, names: Sequence[str]) -> tuple[bytes, bytes]:
    """(certificate, key) PEM of `host`, CN = host, naming `names` too (DNS names or IPs)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    ca_key, ca_cert = ca
    key = ec.generate_private_key(ec.SECP256R1())
    alt: list[x509.GeneralName] = []
    for name in dict.fromkeys([host, *names]):
        try:
            alt.append(x509.IPAddress(ipaddress.ip_address(name)))
        except ValueError:
            alt.append(x509.DNSName(name))
    now = datetime.datetime.now(datetime.UTC)
    usages = [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, host)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=CERT_DAYS))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(alt), critical=False)
            .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    return cert.public_bytes(serialization.Encoding.PEM), _pem_key(key)


def _credentials_text(passwords: dict[str, str], users: Sequence[str]) -> bytes:
    return "".join(f"{u}:{passwords[u]}\n" for u in users).encode()


def init(out: Path, router: str, addresses: Sequence[str], hosts: dict[str, list[str]]) -> None:
    """Write (or complete) `out`: the CA, the router machine's folder with every identity's
    password, and one folder per other host with its behaviours' passwords. What exists is
    kept: the CA, every password, every host's certificate.

    Each host's folder (`<out>/<host>/`: `ca.pem`, `cert.pem`, `key.pem`, `credentials.txt`)
    is to copy to that machine. An identity is an agent's name (one per role: `arbiter`,
    `sim`, ...), a remote behaviour's name, or `operator` (the launcher and the network
    tools). The router derives its access control from the identities of its
    `credentials.txt` (`acl`): every identity may read the arm's keys; each writes only what
    its role publishes."""
    for name in [router, *hosts]:
        _name_check(name, "host")
    for user in (u for users in hosts.values() for u in users):
        _name_check(user, "identity")
    ca = _certificate_authority(out)
    passwords = credentials(out / CREDENTIALS_FILE) if (out / CREDENTIALS_FILE).exists() else {}
    for user in [*ROLES, *(u for users in hosts.values() for u in users)]:
        passwords.setdefault(user, secrets.token_urlsafe(24))
    _write(out / CREDENTIALS_FILE, _credentials_text(passwords, list(passwords)), private=True)
    folders = {router: (list(passwords), [*LOCAL_NAMES, *addresses])}
    folders |= {host: (users, []) for host, users in hosts.items() if host != router}
    for host, (users, names) in folders.items():
        folder = out / host
        if not (folder / CERT_FILE).exists():
            cert, key = _host_certificate(ca, host, names)
            _write(folder / KEY_FILE, key, private=True)
            _write(folder / CERT_FILE, cert)
        _write(folder / CA_FILE, (out / CA_FILE).read_bytes())
        own = folder / CREDENTIALS_FILE
        kept = list(credentials(own)) if own.exists() else []
        _write(own, _credentials_text(passwords, [*dict.fromkeys([*kept, *users])]),
               private=True)


def _host_spec(text: str) -> tuple[str, list[str]]:
    host, _, users = text.partition("=")
    return host, [u.strip() for u in users.split(",") if u.strip()]


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m tendril.security",
        description="Secure mode's files (docs/security.md). `init` writes a certificate "
        "authority into DIR (keep DIR/ca.key on this machine only) and one folder per machine, "
        "DIR/<host>, to copy to that machine and name in its config as security.dir. Run it "
        "again with the same DIR to add a machine or a behaviour: the CA, the passwords and "
        "the certificates already made are kept (restart the router to admit the new ones).")
    sub = p.add_subparsers(dest="command", required=True)
    i = sub.add_parser("init", help="create or complete a secure-mode folder",
                       description="Create or complete DIR: ca.pem, ca.key, credentials.txt "
                       "(every identity), DIR/<router host>/ (every password, for launch.py "
                       "--secure) and DIR/<host>/ per --host (its behaviours' passwords).")
    i.add_argument("--out", metavar="DIR", required=True, type=Path,
                   help="the folder to write; keys and passwords are created mode 0600")
    i.add_argument("--router", metavar="HOST", default=socket.gethostname(),
                   help="the machine running `python launch.py --secure`, its certificate's "
                   "name (default: this machine, %(default)s)")
    i.add_argument("--router-address", metavar="NAME", action="append", default=[],
                   help="another name or IP address other machines connect to the router by "
                   "(tls/NAME:7447; checked against its certificate); repeatable")
    i.add_argument("--host", metavar="HOST=NAMES", action="append", default=[],
                   help="another machine and the behaviours it runs, e.g. wigglebox=wiggle "
                   "(each name gets a password; `operator` lets it use the network tools "
                   "and estop); repeatable")
    args = p.parse_args(argv)
    try:
        hosts = dict(_host_spec(h) for h in args.host)
        init(args.out, args.router, args.router_address, hosts)
    except SecurityError as e:
        print(f"tendril.security: {e}", file=sys.stderr)
        return 2
    for host in [args.router, *hosts]:
        print(f"{args.out / host}/  -> copy to {host}, set security.dir to it")
    return 0


if __name__ == "__main__":
    sys.exit(main())

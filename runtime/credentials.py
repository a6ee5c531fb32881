"""Who may take part in a run, and what each role may say: fresh credentials per run and
the Zenoh access-control rules that bind a role to its own keys.

Every run has its own certificate authority, made in memory when the run is launched;
each role (plant, logger, agent:<j> or agents:<first>-<last>: runtime/groups.py) gets a certificate whose common name is the role,
signed by it, and the authority's key is thrown away, so no other certificate can ever
be made for the run. Peers talk mutual TLS: a process without a certificate of the run
cannot open a session with any peer. Every peer applies the same access-control rules,
deny by default, to what comes in from each certificate's common name: agent j may put
only best/j, control/j and telemetry/j and declare only its liveliness tokens (a process of
several agents: those of each of its robots); the plant
only state/* and record; the logger nothing but its tokens; each may subscribe only to
what its role reads.

Why not Zenoh's user/password authentication: in a mesh of peers each side of a link
must know who the other is, and user/password identifies only the side that connects
(the accepting side stays anonymous to it), so rules by user name let nothing through.
TLS certificates identify both sides.

The launcher hands each child its credentials through the spawn pipe (never argv, never
a file); a role started by hand reads them from `--credentials FILE`, written by
`launch.py --make-credentials DIR` with mode 0600.
"""

from __future__ import annotations

import base64
import json
import os
import stat
from dataclasses import dataclass
from pathlib import Path

from runtime import liveliness
from runtime.groups import agent_groups, agent_roles, robots_of


class CredentialsError(ValueError):
    """A credentials file that cannot be used (exit status 2)."""


@dataclass(frozen=True)
class Credentials:
    """One role's certificate and key, and the run's authority certificate (all PEM)."""

    run_id: str
    role: str
    ca: bytes
    certificate: bytes
    key: bytes

    def tls(self) -> dict:
        """Zenoh's transport/link/tls section: mutual TLS, this certificate both ways.

        Host names are not checked (peers may be anywhere a user puts them): a peer is
        who its certificate, signed by the run's own authority, says it is.
        """
        b64 = {name: base64.b64encode(pem).decode() for name, pem in
               (("ca", self.ca), ("certificate", self.certificate), ("key", self.key))}
        return {"root_ca_certificate_base64": b64["ca"],
                "listen_certificate_base64": b64["certificate"], "listen_private_key_base64": b64["key"],
                "connect_certificate_base64": b64["certificate"], "connect_private_key_base64": b64["key"],
                "enable_mtls": True, "verify_name_on_connect": False}

    def save(self, path: Path) -> None:
        """Write to `path`, readable by its owner only (0600)."""
        text = json.dumps({"run_id": self.run_id, "role": self.role, "ca": self.ca.decode(),
                           "certificate": self.certificate.decode(), "key": self.key.decode()}, indent=2)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(text + "\n")
        os.chmod(path, 0o600)  # also when the file existed with looser permissions

    @classmethod
    def load(cls, path: Path, run_id: str, role: str) -> "Credentials":
        """Read a credentials file for `role` of run `run_id`; CredentialsError says what is wrong."""
        path = Path(path)
        try:
            mode = path.stat().st_mode
            raw = json.loads(path.read_text())
        except OSError as e:
            raise CredentialsError(f"--credentials {path}: cannot read it ({e.strerror})") from None
        except ValueError:
            raise CredentialsError(f"--credentials {path}: not a credentials file (JSON)") from None
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise CredentialsError(f"--credentials {path}: readable by others (mode {stat.S_IMODE(mode):o}); "
                                   f"chmod 600 it")
        if not isinstance(raw, dict) or set(raw) != {"run_id", "role", "ca", "certificate", "key"} or not all(
                isinstance(v, str) for v in raw.values()):
            raise CredentialsError(f"--credentials {path}: expected run_id, role, ca, certificate and key")
        if raw["run_id"] != run_id or raw["role"] != role:
            raise CredentialsError(f"--credentials {path}: made for {raw['role']} of run {raw['run_id']!r}, "
                                   f"not {role} of run {run_id!r}")
        return cls(run_id, role, raw["ca"].encode(), raw["certificate"].encode(), raw["key"].encode())


def roles(robots: int, logger: bool = True, groups=None) -> list[str]:
    """The run's roles: the plant, its agent processes (runtime/groups.py; default one per
    robot), the logger."""
    groups = agent_groups(robots) if groups is None else groups
    return ["plant"] + agent_roles(groups) + (["logger"] if logger else [])


def credentials_file(role: str) -> str:
    """The file name of a role's credentials: agent:<j> as agent-<j>.json (no ':' in a file name)."""
    return role.replace(":", "-") + ".json"


# ---------------------------------------------------------------- access control


def role_keys(role: str, neighbours) -> tuple[list[str], list[str], list[str]]:
    """(keys it may put, keys it may subscribe to, liveliness tokens it may declare), run-relative.
    An agent process's are those of each robot it holds; it subscribes to the bests of the
    neighbours it does not hold (its own robots' go from one to the other in memory)."""
    if role == liveliness.PLANT:
        puts, subs, names = [f"state/{j}" for j in range(len(neighbours))] + ["record"], ["control/*", "telemetry/*"], [role]
    elif role == liveliness.LOGGER:
        puts, subs, names = [], ["state/*", "control/*", "telemetry/*", "record"], [role]
    else:
        robots = robots_of(role)
        puts = [f"{topic}/{j}" for j in robots for topic in ("best", "control", "telemetry")]
        outside = sorted({i for j in robots for i in neighbours[j]} - set(robots))
        subs = [f"state/{j}" for j in robots] + [f"best/{i}" for i in outside]
        names = [liveliness.agent(j) for j in robots] + ([liveliness.process(role)] if len(robots) > 1 else [])
    return puts, subs, [liveliness.key(n) for name in names for n in (name, liveliness.ready(name))]


def access_control(run_id: str, neighbours, groups=None) -> dict:
    """Zenoh's access_control section, deny by default, the same in every peer of the run.

    Checked where a message comes in (ingress) against the sender's certificate name:
    its puts, its liveliness tokens and its subscriptions; and where data goes out
    (egress), that only what a role subscribes to is sent to it.
    """
    p = f"cpso/{run_id}/"
    rules, subjects, policies = [], [], []
    for n, role in enumerate(roles(len(neighbours), groups=groups)):
        puts, subs, tokens = role_keys(role, neighbours)
        mine = []

        def rule(name, messages, flow, keys):
            if keys:
                rules.append({"id": f"{name}{n}", "messages": messages, "flows": [flow], "permission": "allow",
                              "key_exprs": [p + k for k in keys]})
                mine.append(f"{name}{n}")
        rule("put_in_", ["put"], "ingress", puts)
        rule("token_in_", ["liveliness_token"], "ingress", tokens)
        rule("sub_in_", ["declare_subscriber"], "ingress", subs)
        rule("put_out_", ["put"], "egress", subs)
        subjects.append({"id": f"role{n}", "cert_common_names": [role]})
        policies.append({"rules": mine + ["watch_in", "declare_out"], "subjects": [f"role{n}"]})
    rules.append({"id": "watch_in", "messages": ["declare_liveliness_subscriber"], "flows": ["ingress"],
                  "permission": "allow", "key_exprs": [p + liveliness.EVERY]})
    rules.append({"id": "declare_out", "messages": ["declare_subscriber", "liveliness_token",
                                                    "declare_liveliness_subscriber"],
                  "flows": ["egress"], "permission": "allow", "key_exprs": [p + "**"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}

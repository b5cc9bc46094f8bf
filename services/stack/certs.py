"""`htnlift certs DIR --hosts stack=198.18.0.1 --robots robot1`: a CA and the certificates of a
secured stack, made with openssl. Each certificate's common name is its holder's name, which is
what the authorisation policy reads (auth.* on gRPC, the router's access control on the bus):

    ca.pem, ca.key            the CA (keep ca.key off the hosts)
    <host>.pem, <host>.key    a stack host: its services and router (server and client use),
                              valid for the names and addresses given after `=`
    <robot>.pem, <robot>.key  a robot: its controller; named as the robot (fleet.robots)
    operator.pem, .key        the operator's tools (auth.learn, auth.reset, auth.run_episode)

Every certificate is valid for 127.0.0.1 and localhost too, so a host's own health checks and
tools reach its services."""

from __future__ import annotations

import ipaddress
import os
import re
import shutil
import subprocess
from pathlib import Path

from ..common.config import CERT_NAME_PATTERN, RESERVED_ROBOT_NAMES

NAME = re.compile(CERT_NAME_PATTERN)
LOCAL = ("IP:127.0.0.1", "DNS:localhost")


class CertError(ValueError):
    pass


def _alt_names(addresses: list[str]) -> list[str]:
    out = []
    for a in addresses:
        try:
            out.append(f"IP:{ipaddress.ip_address(a)}")
        except ValueError:
            if not re.fullmatch(r"[A-Za-z0-9*][A-Za-z0-9.-]{0,252}", a):
                raise CertError(f"{a!r} is neither an IP address nor a DNS name") from None
            out.append(f"DNS:{a}")
    return out


def parse_holder(spec: str) -> tuple[str, list[str]]:
    """`name` or `name=addr,addr`: the common name and the names and addresses it serves at."""
    name, _, rest = spec.partition("=")
    if not NAME.fullmatch(name):
        raise CertError(f"{name!r} is not a certificate name (letters, digits, _ . -; at most 64)")
    addresses = [a.strip() for a in rest.split(",") if a.strip()]
    return name, [f"DNS:{name}", *_alt_names(addresses)]


class Made(dict):
    """Each holder's certificate path; `kept`: those that existed and were left as they were."""

    def __init__(self) -> None:
        super().__init__()
        self.kept: set[str] = set()


def make_certificates(out: Path, hosts: list[str], robots: list[str], days: int = 365, *, force: bool = False) -> Made:
    """The CA and a certificate for each host, robot and the operator in out; returns each
    holder's certificate path. An existing CA in out is reused, and so is an existing holder's
    certificate and key unless force, so holders can be added later without replacing the keys
    already deployed. Keys are created readable by their owner only (umask 077 while openssl
    writes them)."""
    reserved = sorted(set(robots) & RESERVED_ROBOT_NAMES)
    if reserved:
        raise CertError(f"{', '.join(reserved)}: reserved on the bus, no robot's name")
    if shutil.which("openssl") is None:
        raise CertError("openssl is needed to make certificates")
    out.mkdir(parents=True, exist_ok=True)
    old_umask = os.umask(0o077)
    try:
        return _make(out, hosts, robots, days, force)
    finally:
        os.umask(old_umask)


def _make(out: Path, hosts: list[str], robots: list[str], days: int, force: bool) -> Made:

    def run(*args: str) -> None:
        try:
            subprocess.run(["openssl", *args], cwd=out, check=True, capture_output=True, timeout=60)
        except subprocess.CalledProcessError as exc:
            raise CertError(f"openssl {args[0]} failed: {exc.stderr.decode(errors='replace')[-300:]}") from None
        except subprocess.TimeoutExpired:
            raise CertError(f"openssl {args[0]} took over 60 s") from None

    if not (out / "ca.pem").is_file():
        run("req", "-x509", "-newkey", "rsa:3072", "-nodes", "-days", str(days), "-subj", "/CN=htnlift-CA",
            "-keyout", "ca.key", "-out", "ca.pem")  # fmt: skip
        (out / "ca.key").chmod(0o600)
    holders = [parse_holder(h) for h in hosts] + [parse_holder(r) for r in robots] + [parse_holder("operator")]
    names = [n for n, _ in holders]
    if len(set(names)) != len(names):
        raise CertError(f"a name is given twice: {sorted(n for n in names if names.count(n) > 1)}")
    made = Made()
    for name, alt in holders:
        if not force and (out / f"{name}.pem").is_file() and (out / f"{name}.key").is_file():
            made[name] = out / f"{name}.pem"
            made.kept.add(name)
            continue
        (out / f"{name}.cnf").write_text(
            f"subjectAltName={','.join(dict.fromkeys([*alt, *LOCAL]))}\n"
            "extendedKeyUsage=serverAuth,clientAuth\nbasicConstraints=CA:FALSE\n"
            "keyUsage=digitalSignature,keyEncipherment\n"
        )
        run("req", "-newkey", "rsa:2048", "-nodes", "-subj", f"/CN={name}", "-keyout", f"{name}.key",
            "-out", f"{name}.csr")  # fmt: skip
        run("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
            "-days", str(days), "-extfile", f"{name}.cnf", "-out", f"{name}.pem")  # fmt: skip
        (out / f"{name}.key").chmod(0o600)
        for leftover in (f"{name}.csr", f"{name}.cnf"):
            (out / leftover).unlink(missing_ok=True)
        made[name] = out / f"{name}.pem"
    return made


def certificate_name(path: str | Path) -> str:
    """The common name of a PEM certificate (its holder's name, what the policy reads)."""
    try:
        out = subprocess.run(
            ["openssl", "x509", "-noout", "-subject", "-nameopt", "RFC2253", "-in", str(path)],
            check=True,
            capture_output=True,
            text=True,
            timeout=30,
        ).stdout
    except (OSError, subprocess.SubprocessError) as exc:
        raise CertError(f"cannot read the certificate {Path(path).name}: {type(exc).__name__}") from None
    for part in out.strip().removeprefix("subject=").split(","):
        key, _, value = part.strip().partition("=")
        if key == "CN":
            return value
    raise CertError(f"the certificate {Path(path).name} names no common name")

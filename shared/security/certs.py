"""A run's certificate authority and its per-role certificates (`der certs init` / `der certs issue`).

Every service proves its role with a certificate whose common name is the role (actor, replay, pool,
learner, observer), signed by the deployment's own CA; Zenoh's mutual TLS refuses any peer without one,
and the access-control rules (shared.security.session) match the common name. Keys are ECDSA P-256; private
keys are written 0600 and never overwritten unless asked.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

CERT_ROLES = ("actor", "replay", "pool", "learner", "observer")  # a certificate's common name is one of them
CA_NAME = "ca"
USRPWD_FILE = "users.txt"
DEFAULT_DAYS = 365


class CertError(ValueError):
    """A certificate folder or file that cannot be used; the message names the file and what is wrong."""


@dataclass(frozen=True)
class CertPaths:
    ca: Path
    cert: Path
    key: Path


def role_paths(certs_dir: str | Path, role: str) -> CertPaths:
    d = Path(certs_dir)
    return CertPaths(ca=d / f"{CA_NAME}.pem", cert=d / f"{role}.pem", key=d / f"{role}.key")


def _write_private(path: Path, data: bytes, force: bool) -> None:
    if path.exists() and not force:
        raise CertError(f"{path} exists; pass --force to overwrite it")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)


def _write_public(path: Path, data: bytes, force: bool) -> None:
    if path.exists() and not force:
        raise CertError(f"{path} exists; pass --force to overwrite it")
    path.write_bytes(data)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _name(common_name: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "der"),
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        ]
    )


def init_ca(certs_dir: str | Path, days: int = DEFAULT_DAYS, force: bool = False) -> CertPaths:
    """Make a new CA in `certs_dir` (ca.pem, ca.key)."""
    d = Path(certs_dir)
    d.mkdir(parents=True, exist_ok=True)
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.timezone.utc)
    name = _name(f"der-ca-{secrets.token_hex(4)}")  # each deployment's CA its own name
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )  # fmt: skip
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    paths = role_paths(d, CA_NAME)
    _write_private(paths.key, _key_pem(key), force)
    _write_public(paths.ca, cert.public_bytes(serialization.Encoding.PEM), force)
    return paths


def _load_ca(certs_dir: Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    paths = role_paths(certs_dir, CA_NAME)
    for p in (paths.ca, paths.key):
        if not p.is_file():
            raise CertError(f"{p} not found: make the CA first with `der certs init {certs_dir}`")
    try:
        cert = x509.load_pem_x509_certificate(paths.ca.read_bytes())
        key = serialization.load_pem_private_key(paths.key.read_bytes(), password=None)
    except ValueError as e:
        raise CertError(f"the CA in {certs_dir} cannot be read: {e}") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise CertError(f"{paths.key} is not an EC private key")
    return cert, key


def _san(hosts: list[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


def issue(
    certs_dir: str | Path,
    role: str,
    hosts: list[str] | None = None,
    days: int = DEFAULT_DAYS,
    force: bool = False,
    out_name: str | None = None,
) -> CertPaths:
    """Issue `<out_name or role>.pem/.key` in `certs_dir`, signed by its CA, with the role as common name.

    `hosts` (DNS names or IP addresses) go into the subject alternative names, for deployments that check
    names on connect (bus.security.verify_names); localhost and 127.0.0.1 are always there.
    """
    if role not in CERT_ROLES:
        raise CertError(f"role {role!r} is not one of {', '.join(CERT_ROLES)}")
    d = Path(certs_dir)
    ca_cert, ca_key = _load_ca(d)
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.timezone.utc)
    all_hosts = list(dict.fromkeys(["localhost", "127.0.0.1", *(hosts or [])]))
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(role))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
            critical=False,
        )
        .add_extension(_san(all_hosts), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    name = out_name or role
    paths = CertPaths(ca=role_paths(d, CA_NAME).ca, cert=d / f"{name}.pem", key=d / f"{name}.key")
    _write_private(paths.key, _key_pem(key), force)
    _write_public(paths.cert, cert.public_bytes(serialization.Encoding.PEM), force)
    return paths


def write_usrpwd(certs_dir: str | Path, force: bool = False) -> Path:
    """`users.txt`: one 'role:password' line per role, random passwords, 0600 (bus.security.usrpwd_file)."""
    path = Path(certs_dir) / USRPWD_FILE
    text = "".join(f"{role}:{secrets.token_urlsafe(24)}\n" for role in CERT_ROLES)
    _write_private(path, text.encode(), force)
    return path


def bundle(certs_dir: str | Path, role: str, out_dir: str | Path, name: str | None = None) -> CertPaths:
    """Copy what one service of `role` needs, and nothing else, into `out_dir`: the CA's certificate and the
    role's certificate and key (`<name or role>` in `certs_dir`), as `ca.pem`, `<role>.pem`, `<role>.key`
    (0600). What a host, or a container, that runs only that role gets; never the CA's key. Replaces what
    `out_dir` held, so running it again after a re-issue brings the copy up to date."""
    if role not in CERT_ROLES:
        raise CertError(f"role {role!r} is not one of {', '.join(CERT_ROLES)}")
    src = Path(certs_dir)
    stem = name or role
    paths = CertPaths(ca=src / f"{CA_NAME}.pem", cert=src / f"{stem}.pem", key=src / f"{stem}.key")
    for p in (paths.ca, paths.cert, paths.key):
        if not p.is_file():
            raise CertError(f"{p} not found (der certs init {src} makes it)")
    if common_name(paths.cert) != role:
        raise CertError(f"{paths.cert} is a {common_name(paths.cert)!r} certificate, not {role!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dest = role_paths(out, role)
    _write_public(dest.ca, paths.ca.read_bytes(), force=True)
    _write_public(dest.cert, paths.cert.read_bytes(), force=True)
    _write_private(dest.key, paths.key.read_bytes(), force=True)
    return dest


def init(certs_dir: str | Path, hosts: list[str] | None = None, days: int = DEFAULT_DAYS,
         force: bool = False) -> list[CertPaths]:  # fmt: skip
    """A new CA, one certificate per role and a usrpwd file: what one machine (`der run`) needs."""
    init_ca(certs_dir, days, force)
    issued = [issue(certs_dir, role, hosts, days, force) for role in CERT_ROLES]
    write_usrpwd(certs_dir, force)
    return issued


def common_name(cert_path: str | Path) -> str:
    """The common name of a PEM certificate (its role)."""
    try:
        cert = x509.load_pem_x509_certificate(Path(cert_path).read_bytes())
    except (OSError, ValueError) as e:
        raise CertError(f"{cert_path}: not a readable PEM certificate ({e})") from None
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if names else ""


def check_role_cert(paths: CertPaths, role: str) -> None:
    """Refuse, with the file named, a certificate set a service of `role` cannot use."""
    for what, p in (("CA certificate", paths.ca), ("certificate", paths.cert), ("private key", paths.key)):
        if not p.is_file():
            raise CertError(f"{what} {p} not found (make them with `der certs init DIR`, "
                            f"or `der certs issue DIR {role}`)")  # fmt: skip
    cn = common_name(paths.cert)
    if cn != role:
        raise CertError(f"{paths.cert} is a certificate for {cn!r}, not for this service's role {role!r}")
    try:
        cert = x509.load_pem_x509_certificate(paths.cert.read_bytes())
    except ValueError as e:
        raise CertError(f"{paths.cert}: {e}") from None
    now = dt.datetime.now(dt.timezone.utc)
    if cert.not_valid_after_utc < now:
        raise CertError(f"{paths.cert} expired on {cert.not_valid_after_utc:%Y-%m-%d}")
    try:
        cas = x509.load_pem_x509_certificates(paths.ca.read_bytes())  # one CA, or a bundle
    except ValueError as e:
        raise CertError(f"CA certificate {paths.ca}: {e}") from None
    if not any(_issued_by(cert, ca) for ca in cas):
        raise CertError(
            f"{paths.cert} is not signed by the CA in {paths.ca}: the run's peers would refuse it"
        )


def _issued_by(cert: x509.Certificate, ca: x509.Certificate) -> bool:
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        return False
    return True

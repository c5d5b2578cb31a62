"""Identities: a certificate authority and one key pair per participant of a swarm.

Layout of a PKI folder (``lcv pki init DIR --robots r0,r1``)::

    DIR/ca.pem, DIR/ca.key           the authority (keep ca.key off the robots)
    DIR/<name>/cert.pem, key.pem     one identity; ca.pem beside them, so the folder is all a
    DIR/<name>/ca.pem                participant needs (``--identity DIR/<name>``)

An identity's name is its certificate's common name and says its role: ``world`` (also the
router), ``robot-<id>``, ``operator`` (parameters, e-stop), ``tuner`` (episode requests) and
``observer`` (read only). Keys are ECDSA P-256, written 0600 in folders 0700. Made with the
``cryptography`` package.
"""

from __future__ import annotations

import binascii
import os
from dataclasses import dataclass
from pathlib import Path

from lcv import files
from lcv.errors import ConfigError, UserError
from lcv.keys import check_name

ROLES = ("world", "operator", "tuner", "observer")
ROBOT_PREFIX = "robot-"


def robot_identity(rid: str) -> str:
    return ROBOT_PREFIX + check_name(rid, "robot id")


def role_of(name: str) -> tuple[str, str | None]:
    """(role, robot id or None) of an identity name."""
    if name.startswith(ROBOT_PREFIX):
        return "robot", name[len(ROBOT_PREFIX) :]
    if name in ROLES:
        return name, None
    raise ConfigError(f"identity {name!r}: not a role of lcv ({', '.join(ROLES)}, robot-<id>)")


@dataclass(frozen=True)
class Identity:
    """One participant's certificate, key and the authority's certificate (paths)."""

    name: str
    cert: Path
    key: Path
    ca: Path

    @classmethod
    def load(cls, folder: str | Path) -> Identity:
        """The identity in ``folder`` (cert.pem, key.pem, ca.pem); a UserError naming what is missing."""
        folder = Path(folder)
        files = {f: folder / f for f in ("cert.pem", "key.pem", "ca.pem")}
        missing = [f for f, p in files.items() if not p.is_file()]
        if missing:
            raise UserError(f"--identity {folder}: missing {', '.join(missing)} (make one with lcv pki init)")
        if files["key.pem"].stat().st_mode & 0o077:
            raise UserError(f"--identity {folder}: key.pem is readable by others; chmod 600 it")
        return cls(
            name=common_name(files["cert.pem"]), cert=files["cert.pem"], key=files["key.pem"], ca=files["ca.pem"]
        )


def common_name(cert_file: Path) -> str:
    """The subject's common name of a PEM certificate. Read from its DER with the standard
    library (cryptography costs a robot's process 6 MB; tests/test_trust.py checks the two agree)."""
    try:
        return der_common_name(_pem_der(cert_file.read_text()))
    except (ValueError, IndexError, UnicodeDecodeError) as e:
        raise UserError(f"{cert_file}: not a certificate lcv can read ({e})") from None


def _pem_der(text: str) -> bytes:
    begin, end = "-----BEGIN CERTIFICATE-----", "-----END CERTIFICATE-----"
    if begin not in text or end not in text:
        raise ValueError("no PEM certificate block")
    return binascii.a2b_base64(text.split(begin, 1)[1].split(end, 1)[0])


def _der(data: bytes, at: int) -> tuple[int, int, int]:
    """One DER element at ``at``: (tag, start of its content, end of its content)."""
    tag, n = data[at], data[at + 1]
    at += 2
    if n & 0x80:  # long form: the next n & 0x7f bytes are the length
        k = n & 0x7F
        n = int.from_bytes(data[at : at + k], "big")
        at += k
    if at + n > len(data):
        raise ValueError("truncated DER")
    return tag, at, at + n


_CN_OID = bytes([0x06, 0x03, 0x55, 0x04, 0x03])  # 2.5.4.3, commonName


def der_common_name(der: bytes) -> str:
    """The subject's commonName of a DER X.509 certificate (RFC 5280: Certificate -> tbsCertificate
    -> [version], serial, signature, issuer, validity, subject)."""
    _, tbs, _ = _der(der, 0)  # Certificate
    _, at, _ = _der(der, tbs)  # tbsCertificate: its fields follow
    fields: list[tuple[int, int, int]] = []
    while len(fields) < 6:
        tag, start, end = _der(der, at)
        if not (fields == [] and tag == 0xA0):  # skip the optional explicit version
            fields.append((tag, start, end))
        at = end
    _, at, subject_end = fields[4]
    while at < subject_end:  # RDN sets of (OID, value) sequences
        _, set_start, set_end = _der(der, at)
        _, seq, _ = _der(der, set_start)
        if der[seq : seq + len(_CN_OID)] == _CN_OID:
            _, value, value_end = _der(der, seq + len(_CN_OID))
            return der[value:value_end].decode("utf-8")
        at = set_end
    raise ValueError("the subject has no common name")


def _private_dir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    os.chmod(path, 0o700)
    return path


def init(
    folder: str | Path,
    robots: list[str] | tuple[str, ...],
    days: int = 365,
    hosts: tuple[str, ...] = ("localhost", "127.0.0.1"),
) -> list[str]:
    """Make (or complete) a PKI in ``folder``: the authority if there is none, then every missing
    identity of the roles and robots. Idempotent: existing identities are kept. ``hosts``: the
    names and addresses the world's (the router's) certificate is valid for; clients check it,
    so no other identity can pose as the router. Returns the names made."""
    import datetime  # (here, as cryptography: making identities is the base station's work)
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    folder = _private_dir(Path(folder))
    now = datetime.datetime.now(datetime.UTC)
    pem = serialization.Encoding.PEM
    ca_cert_file, ca_key_file = folder / "ca.pem", folder / "ca.key"
    made = []
    if ca_cert_file.exists() != ca_key_file.exists():
        raise UserError(
            f"{folder}: has one of ca.pem and ca.key but not the other (removed by hand?); if no "
            "robot holds an identity from it, remove the folder and run lcv pki init again"
        )
    if not ca_cert_file.exists():
        new_key = ec.generate_private_key(ec.SECP256R1())
        authority = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "lcv-swarm authority")])
        ca = (
            x509.CertificateBuilder()
            .subject_name(authority)
            .issuer_name(authority)
            .public_key(new_key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=days))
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
            )
            .sign(new_key, hashes.SHA256())
        )
        key_pem = new_key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
        key_tmp = files.stage_file(ca_key_file, key_pem, 0o600)
        try:
            cert_tmp = files.stage_file(ca_cert_file, ca.public_bytes(pem), 0o644)
        except BaseException:
            key_tmp.unlink(missing_ok=True)  # no stray copy of the authority's key
            raise
        os.replace(key_tmp, ca_key_file)  # back to back: only a kill between the two renames tears the pair
        os.replace(cert_tmp, ca_cert_file)
        made.append("ca")
    ca = x509.load_pem_x509_certificate(ca_cert_file.read_bytes())
    ca_key = serialization.load_pem_private_key(ca_key_file.read_bytes(), password=None)
    if not isinstance(ca_key, ec.EllipticCurvePrivateKey):
        raise UserError(f"{ca_key_file}: not an lcv authority key (ECDSA)")
    names = [*ROLES, *(robot_identity(r) for r in robots)]
    sans: list[x509.GeneralName] = []
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    for name in names:
        d = folder / name
        if (d / "cert.pem").exists() and (d / "key.pem").exists():
            continue
        _private_dir(d)
        key = ec.generate_private_key(ec.SECP256R1())
        builder = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False,
            )
        )
        own_name = [x509.DNSName(f"{name}.lcv.invalid")]  # never a host: only the world can be the router
        builder = builder.add_extension(
            x509.SubjectAlternativeName(sans if name == "world" else own_name), critical=False
        )
        cert = builder.sign(ca_key, hashes.SHA256())
        # each file whole (a killed init tears none); the certificate last: an identity is whole once it has one
        files.write_text_atomic(
            d / "key.pem",
            key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()),
            0o600,
        )
        files.write_text_atomic(d / "ca.pem", ca_cert_file.read_bytes(), 0o644)
        files.write_text_atomic(d / "cert.pem", cert.public_bytes(pem), 0o644)
        made.append(name)
    return made


def identities(folder: str | Path) -> list[str]:
    """The identity names of a PKI folder."""
    return sorted(p.name for p in Path(folder).iterdir() if (p / "cert.pem").is_file())

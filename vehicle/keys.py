"""Per-car Ed25519 keys and the fleet roster that binds each car id to its public key.

- A car's key file is its Ed25519 private key, PEM (PKCS #8, unencrypted), created with mode 0600 by
  `marlcc-vehicle keys --out car3.key --id 3`, which prints the roster line of its public key.
- The roster is a TOML file, one line per car: the public key as base64 of its 32 raw bytes.

      fleet = "lab"        # optional: a car of another fleet refuses this roster
      [cars]
      0 = "mWm3i0Q...="
      1 = "0l8cQ5e...="

- What is signed: a context string naming the message kind and the fleet, then the message's signed bytes
  (`shared.belief`: everything but the signature, so car id, epoch, sequence number and stamp are covered).
  The fleet in the context keeps a message of one fleet from verifying in another that shares keys.
- A status message (shared.topics.STATUS) is its JSON text followed by a 64-byte signature over a context
  with the fleet and the car id, then the text (`Signer.sign_status`, `Roster.open_status`).

Loading errors are `ConfigError`s naming the config key; verification never raises.
"""

from __future__ import annotations

import base64
import binascii
import json
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from marlcc.shared import belief as belief_codec
from marlcc.shared import topics
from marlcc.vehicle.config import CarConfig, ConfigError

CONTEXT = b"marlcc belief v2\0"
STATUS_CONTEXT = b"marlcc status v1\0"


def context(fleet: str) -> bytes:
    """The bytes signed before every belief of `fleet`."""
    return CONTEXT + fleet.encode() + b"\0"


def status_context(fleet: str, car_id: int) -> bytes:
    """The bytes signed before car `car_id`'s status JSON."""
    return STATUS_CONTEXT + fleet.encode() + b"\0" + str(car_id).encode() + b"\0"


def public_text(key: Ed25519PublicKey) -> str:
    """A public key as the roster writes it: base64 of the 32 raw bytes."""
    raw = key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return base64.b64encode(raw).decode()


def parse_public(text: str) -> Ed25519PublicKey:
    """The roster's base64 text back to a key (ValueError if it is not 32 bytes of base64)."""
    try:
        raw = base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise ValueError(f"not base64: {exc}") from None
    if len(raw) != 32:
        raise ValueError(f"an Ed25519 public key is 32 bytes, got {len(raw)}")
    return Ed25519PublicKey.from_public_bytes(raw)


def write_private_key(path: str | Path, key: Ed25519PrivateKey | None = None) -> Ed25519PrivateKey:
    """Create a key file (mode 0600; refuses to overwrite an existing file). Returns the key."""
    key = key or Ed25519PrivateKey.generate()
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(pem)
    return key


def read_private_key(path: str | Path, config_key: str = "security.key_file") -> Ed25519PrivateKey:
    try:
        key = serialization.load_pem_private_key(Path(path).read_bytes(), password=None)
    except FileNotFoundError:
        raise ConfigError(f"{config_key}: {path} not found (create it with `marlcc-vehicle keys`)") from None
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{config_key}: {path} is not an unencrypted PEM private key ({exc})") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise ConfigError(f"{config_key}: {path} holds a {type(key).__name__}, not an Ed25519 key")
    return key


@dataclass(frozen=True)
class Signer:
    """Signs this car's beliefs (`shared.belief.encode(msg, signer.sign)`)."""

    car_id: int
    fleet: str
    key: Ed25519PrivateKey

    def sign(self, signed_bytes: bytes) -> bytes:
        return self.key.sign(context(self.fleet) + signed_bytes)

    def sign_status(self, text: bytes) -> bytes:
        """A status message: the JSON text, then its signature."""
        return text + self.key.sign(status_context(self.fleet, self.car_id) + text)


class Roster:
    """Car id -> public key of one fleet; `verify` checks a decoded belief's signature and never raises."""

    def __init__(self, fleet: str, keys: dict[int, Ed25519PublicKey]) -> None:
        self.fleet = fleet
        self.keys = dict(keys)
        self._context = context(fleet)

    def __contains__(self, car_id: object) -> bool:
        return car_id in self.keys

    @property
    def max_id(self) -> int:
        """The largest car id of the fleet (the key parser refuses ids above it); -1 when empty."""
        return max(self.keys, default=-1)

    def verify(self, msg: belief_codec.Belief) -> bool:
        """True if msg carries a signature by its signer's roster key over its signed bytes."""
        key = self.keys.get(msg.signer_id)  # type: ignore[arg-type]
        if key is None or msg.signature is None:
            return False
        try:
            key.verify(msg.signature, self._context + msg.signed_bytes)
        except (InvalidSignature, ValueError, TypeError):
            return False
        return True

    def open_status(self, car_id: int, payload: bytes) -> bytes | None:
        """The JSON text of a status message signed by car `car_id`'s roster key, else None. Never raises."""
        key = self.keys.get(car_id)
        if key is None or not isinstance(payload, bytes) or len(payload) <= belief_codec.SIGNATURE_SIZE:
            return None
        text, signature = payload[: -belief_codec.SIGNATURE_SIZE], payload[-belief_codec.SIGNATURE_SIZE :]
        try:
            key.verify(signature, status_context(self.fleet, car_id) + text)
        except (InvalidSignature, ValueError, TypeError):
            return None
        return text

    def to_toml(self) -> str:
        lines = [f"fleet = {json.dumps(self.fleet)}", "", "[cars]"]
        lines += [f'{car_id} = "{public_text(key)}"' for car_id, key in sorted(self.keys.items())]
        return "\n".join(lines) + "\n"

    @classmethod
    def load(cls, path: str | Path, fleet: str, config_key: str = "security.roster") -> Roster:
        """Read and check a roster file: every id a car id, every key a valid Ed25519 public key."""
        try:
            data = tomllib.loads(Path(path).read_text())
        except FileNotFoundError:
            raise ConfigError(f"{config_key}: {path} not found") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{config_key}: {path} is not valid TOML ({exc})") from None
        unknown = sorted(set(data) - {"fleet", "cars"})
        if unknown:
            raise ConfigError(f"{config_key}: {path}: unknown key {unknown[0]!r} (known: cars, fleet)")
        if data.get("fleet", fleet) != fleet:
            raise ConfigError(f"{config_key}: {path} is the roster of fleet {data['fleet']!r}, not of {fleet!r}")
        cars = data.get("cars")
        if not isinstance(cars, dict) or not cars:
            raise ConfigError(f"{config_key}: {path} has no [cars] table")
        keys = {}
        for name, text in cars.items():
            if not (name.isascii() and name.isdigit() and int(name) <= topics.MAX_CAR_ID):
                raise ConfigError(f"{config_key}: {path}: cars.{name}: not a car id (0..{topics.MAX_CAR_ID})")
            try:
                keys[int(name)] = parse_public(text if isinstance(text, str) else "")
            except ValueError as exc:
                raise ConfigError(f"{config_key}: {path}: cars.{name}: {exc}") from None
        return cls(fleet, keys)


@dataclass(frozen=True)
class Security:
    """What the runtime signs and verifies with."""

    signer: Signer | None
    """None: this car publishes unsigned beliefs (security.required = false and no key file)."""
    roster: Roster
    """Empty when no roster is configured: every peer's belief is then dropped."""


def load_security(cfg: CarConfig) -> Security:
    """The car's signer and its fleet's roster from `[security]`; ConfigError on anything missing or wrong.

    With security.required (the default) both files must be there and the roster must bind this car's id
    to this car's public key. Without it, a missing file is allowed: the car then signs nothing and,
    holding no roster, accepts no peer's belief (nothing unsigned is ever accepted)."""
    sec = cfg.security
    fleet, car_id = cfg.car.fleet, cfg.car.id
    for name in ("key_file", "roster"):
        if sec.required and not getattr(sec, name):
            raise ConfigError(f"security.{name}: required (create keys and a roster with `marlcc-vehicle keys`; "
                              "security.required = false runs a car alone, unsigned)")
    signer = Signer(car_id, fleet, read_private_key(sec.key_file)) if sec.key_file else None
    roster = Roster.load(sec.roster, fleet) if sec.roster else Roster(fleet, {})
    if signer is not None and sec.roster:
        own = public_text(signer.key.public_key())
        listed = roster.keys.get(car_id)
        if listed is None or public_text(listed) != own:
            raise ConfigError(f"security.roster: {sec.roster} does not bind car {car_id} to the public key of "
                              f"{sec.key_file} ({own})")
    return Security(signer, roster)


def provision_fleet(directory: str | Path, fleet: str, car_ids: list[int]) -> tuple[dict[int, Path], Path]:
    """A fresh key file per car and the fleet's roster under `directory` (the HIL fleet, tests):
    (car id -> key file, roster file)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    files, keys = {}, {}
    for car_id in car_ids:
        files[car_id] = directory / f"car{car_id}.key"
        files[car_id].unlink(missing_ok=True)
        keys[car_id] = write_private_key(files[car_id]).public_key()
    roster = directory / "roster.toml"
    roster.write_text(Roster(fleet, keys).to_toml())
    return files, roster


def write_tls_certificates(directory: str | Path, common_names: list[str],
                           days: int = 365) -> tuple[Path, dict[str, tuple[Path, Path]]]:
    """A fleet CA and one certificate per common name (car<id>, monitor) under `directory`, for Zenoh mTLS
    (config zenoh.tls_*): (CA certificate, name -> (certificate, private key)). P-256 keys; every certificate
    also names localhost and 127.0.0.1. The HIL fleet and the tests use it; a real fleet may use its own CA."""
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.UTC)

    def build(name: str, key: ec.EllipticCurvePrivateKey, issuer: x509.Name, ca: bool) -> x509.CertificateBuilder:
        builder = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
                   .issuer_name(issuer).public_key(key.public_key()).serial_number(x509.random_serial_number())
                   .not_valid_before(now - datetime.timedelta(minutes=5))
                   .not_valid_after(now + datetime.timedelta(days=days))
                   .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
        if not ca:
            builder = builder.add_extension(x509.SubjectAlternativeName(
                [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
        return builder

    def write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
        path.unlink(missing_ok=True)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "wb") as fh:
            fh.write(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                       serialization.NoEncryption()))

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "marlcc fleet CA")])
    ca_cert = build("marlcc fleet CA", ca_key, ca_name, True).sign(ca_key, hashes.SHA256())
    ca_path = directory / "ca.pem"
    ca_path.write_bytes(ca_cert.public_bytes(serialization.Encoding.PEM))
    out = {}
    for name in common_names:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = build(name, key, ca_name, False).sign(ca_key, hashes.SHA256())
        out[name] = (directory / f"{name}.pem", directory / f"{name}.tls.key")
        out[name][0].write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        write_key(out[name][1], key)
    return ca_path, out

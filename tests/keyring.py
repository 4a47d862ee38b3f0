"""Deterministic Ed25519 keys of a test fleet (car i's key from a fixed seed), its roster, and signing helpers."""

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from marlcc.shared import belief
from marlcc.vehicle.keys import Roster, Signer

CARS = range(6)
"""Ids of the test fleet's roster."""


def private_key(car_id: int) -> Ed25519PrivateKey:
    return Ed25519PrivateKey.from_private_bytes(bytes([car_id + 1]) * 32)


def roster(fleet: str, cars=CARS) -> Roster:
    return Roster(fleet, {i: private_key(i).public_key() for i in cars})


def signed(msg: belief.Belief, fleet: str, key_of: int | None = None) -> bytes:
    """msg encoded and signed with car `key_of`'s key (default: its signer id, else its car id)."""
    signer = msg.car_id if msg.signer_id is None else msg.signer_id
    return belief.encode(msg, Signer(signer, fleet, private_key(signer if key_of is None else key_of)).sign)

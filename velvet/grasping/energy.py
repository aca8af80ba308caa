"""Eq. 1 of the paper: the contact energy of a gripper state against an object.

    E(P, alpha) = sum_c ( 1 - n_c . o_c / |o_c|  +  |o_c| / s )

o_c is the vector from preset contact c to the closest point on the object's surface, n_c the
contact's outward unit normal and s the distance scale. A touching, aligned contact adds 0; the
alignment term adds up to 2 per contact; every s of distance adds 1.

Choice of s (see tests/grasping/test_energy.py): with E_max = 20 and the 4 pinch / 5 envelope
contacts of the Velvet Fingers model, s = 3 mm accepts a contact set whose mean distance is at
most 15 mm (pinch) or 12 mm (envelope) when aligned, and rejects one that is 2 cm off everywhere
(E = 26.7 pinch, 33.3 envelope) whatever its alignment: E_max then means "within about a finger
thickness of touching". GraspIt's CONTACT_ENERGY has the same shape with s = 50 mm, averaged over
contacts; with that weighting E_max = 20 would accept contacts a metre away.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

__all__ = ["DEFAULT_DISTANCE_SCALE_M", "contact_energy_terms", "contact_energy"]

#: s of Eq. 1 (see the module docstring for why 3 mm).
DEFAULT_DISTANCE_SCALE_M = 0.003

#: Below this distance (m) a contact touches: its direction term is 0 (o_c has no direction).
#: open3d answers in float32 (~1e-8 m resolution on 0.1 m coordinates): 1 micrometre is "touching".
TOUCH_EPSILON_M = 1e-6


def contact_energy_terms(contacts: np.ndarray, normals: np.ndarray, closest: np.ndarray, *,
                         distance_scale_m: float = DEFAULT_DISTANCE_SCALE_M) -> tuple[np.ndarray, np.ndarray]:
    """Per-contact terms of Eq. 1.

    Args:
        contacts: (..., C, 3) contact points (any frame, metres).
        normals: (..., C, 3) outward unit normals, same frame.
        closest: (..., C, 3) closest surface points to the contacts, same frame.

    Returns:
        ``(alignment (..., C), distance (..., C))``: 1 - cos(angle(n_c, o_c)) and |o_c| in metres.
    """
    o = np.asarray(closest, dtype=np.float64) - np.asarray(contacts, dtype=np.float64)
    dist = np.linalg.norm(o, axis=-1)
    dot = np.einsum("...i,...i->...", np.asarray(normals, dtype=np.float64), o)
    cos = np.divide(dot, dist, out=np.ones_like(dist), where=dist > TOUCH_EPSILON_M)
    return 1.0 - cos, dist


def contact_energy(contacts: np.ndarray, normals: np.ndarray,
                   closest_points: Callable[[np.ndarray], np.ndarray], *,
                   distance_scale_m: float = DEFAULT_DISTANCE_SCALE_M) -> np.ndarray:
    """Eq. 1 for a batch of states.

    Args:
        contacts: (..., C, 3) contact points in the object frame, metres.
        normals: (..., C, 3) outward unit contact normals in the object frame.
        closest_points: maps (N, 3) points to their (N, 3) closest points on the object surface
            (e.g. :meth:`ObjectGeometry.closest_points`, open3d RaycastingScene).
        distance_scale_m: s of Eq. 1, metres.

    Returns:
        (...,) energies (dimensionless, >= 0).
    """
    contacts = np.asarray(contacts, dtype=np.float64)
    closest = closest_points(contacts.reshape(-1, 3)).reshape(contacts.shape)
    alignment, dist = contact_energy_terms(contacts, normals, closest, distance_scale_m=distance_scale_m)
    return (alignment + dist / distance_scale_m).sum(axis=-1)

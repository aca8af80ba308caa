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

The planner's default is the velvet energy (:class:`VelvetEnergyConfig`, :func:`velvet_energy`):
Eq. 1 with the alignment weighed as much as a few millimetres, plus a friction-cone term that asks
the surface normals at opposing contacts to lie within atan(mu) of the axis between them (what
Eq. 1 lacks: it accepts fingertips resting splayed on one face). ``PlannerConfig(energy="paper")``
keeps Eq. 1 as published.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

__all__ = ["DEFAULT_DISTANCE_SCALE_M", "ENERGIES", "VelvetEnergyConfig", "contact_energy_terms", "contact_energy",
           "antipodal_terms", "push_terms", "gravity_lever", "distance_field_normals", "velvet_energy"]

#: Energies the planner can minimise: the paper's Eq. 1, or velvet's (Eq. 1 recalibrated plus an
#: antipodal friction-cone term, see :class:`VelvetEnergyConfig`).
ENERGIES = ("paper", "velvet")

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


@dataclass(frozen=True)
class VelvetEnergyConfig:
    """The velvet energy: Eq. 1 with recalibrated weights plus a friction-cone (antipodal) term.

        E = sum_c ( w_a (1 - n_c . o_c / |o_c|) + |o_c| / s + w_p max(0, angle(n_c, -m_c) - atan mu) )
            + w_f sum_(i, j) ( max(0, angle(m_i, u_ij) - atan mu) + max(0, angle(m_j, -u_ij) - atan mu) )
            + w_l sum_(k, l) | |o_k| - |o_l| | / s
            + lever(c, axis) / s_g

    (i, j) are the opposing contact pairs (same place on the plus and the minus finger), q their
    closest surface points, u_ij = (q_i - q_j) / |q_i - q_j| the grasp axis and m the outward surface
    normals at q. A pair squeezes the object only if both surface normals lie in the friction cone
    about that axis; the paper's energy never asks for it (on box_flat its best pinches rest splayed
    fingertips on one face, which needs mu >= cot alpha ~ 1.15 to lift, issue 15).

    The push term asks each contact's own normal n_c (the direction the belt presses) to lie in the
    friction cone about the inward surface normal -m_c at its closest point. The antipodal term
    alone accepts splayed fingertips pinching two parallel faces: their surface normals are
    antipodal, but a finger at opening alpha presses its tip at 90 deg - alpha to the face, and
    beyond atan(mu) the squeeze itself pushes the object out of the hand (measured: the top pinches
    of the flat box, alpha ~ 62 deg, and of the drum, ~ 47 deg, slid out under the lift although
    their surface normals were antipodal).

    The line term sums over the width pairs (k, l): the two contacts at the same place on a phalanx,
    one either side of its centre line across the belt's width. A phalanx flush with a face or an edge
    touches it along a line and is equally far from it at both; one turned a few degrees touches it
    at a corner only, and two corner contacts diagonally across a box let it pivot out of the hand
    (measured: the flat box's top-down pinches, planned 3-7 deg off its edges, held 0 of 10; the same
    grasps turned onto its edges held 3 of 3; the sum of distances alone hardly changes with that turn).
    Only the pinch has width pairs: the envelope's contacts lie on the phalanges' centre lines.

    The optional gravity term (:func:`gravity_lever`) weighs where the centre of mass c hangs from the grasp
    axis (through the mean midpoint of the opposing pairs' closest points, along their mean axis),
    with gravity along the object frame's -z (the resting pose the grasp is executed in): two
    contacts resist a turn about their axis only by torsional friction, a few mm of patch, so a
    centre of mass beside the axis twists the object out and one above it is an inverted pendulum
    (the keg pinched 3.4 cm below its centre of mass swung 20 deg in the fingers during the lift).

    Attributes:
        distance_scale_m: s (5 mm instead of 3 mm: with w_a it lets the alignment weigh as much as a
            few millimetres, where at 3 mm it was 2-12 % of the energy).
        alignment_weight: w_a (4: a contact 41 deg off its normal costs as much as 5 mm of distance).
        friction_mu: mu of the cone (0.5, below the simulated belt-object 0.8 for a margin: the
            cone half-angle is 26.6 deg).
        antipodal_weight: w_f per radian outside the cone (6: fingertips splayed on one face, 63 deg
            outside on both sides, add 13 of E_max = 20; an antipodal pair adds 0).
        push_weight: w_p per radian by which a contact's normal leaves the cone about the inward
            surface normal (see above; 6 like w_f: on the five paper objects, 40 pinches each, the
            10 best held 20 of 50 with it, 18 without).
        line_weight: w_l, per distance scale of difference between the two contacts of a width pair
            (4: a 7 cm fingertip turned 3 deg off a box edge, 1.8 mm, adds 1.5; flush adds 0).
        lever_scale_m: s_g, the lever (m) that costs 1 (None, the default: no gravity term). Tried
            at 1 cm (a keg pinched 3.4 cm below its centre of mass adds 3.4) on the five paper
            objects, 40 grasps per flavour, the 10 best tested: it held fewer (pinch 17 of 50
            instead of 21, envelope 10 of 40 instead of 20; the keg held none either way), so it
            is off.
        palm_lift_m: the envelope's palm contact sits this far above the proximal joints' height
            (None: the belt inset, i.e. the belt surface of the open fingers' roots, the deepest an
            object can reach between them; the paper's contact at the joint height is 12-14 mm below
            anything the box or the ball can touch and supplied half of every envelope energy).
    """

    distance_scale_m: float = 0.005
    alignment_weight: float = 4.0
    friction_mu: float = 0.5
    antipodal_weight: float = 6.0
    push_weight: float = 6.0
    line_weight: float = 4.0
    lever_scale_m: float | None = None
    palm_lift_m: float | None = None

    def __post_init__(self) -> None:
        from ..errors import ConfigError

        if self.distance_scale_m <= 0 or self.alignment_weight < 0 or self.friction_mu < 0 \
                or self.antipodal_weight < 0 or self.push_weight < 0 or self.line_weight < 0 \
                or (self.lever_scale_m is not None and not self.lever_scale_m > 0):
            raise ConfigError("VelvetEnergyConfig: distance_scale_m must be > 0, the weights and mu >= 0")

    @property
    def inv_lever_scale(self) -> float:
        """1 / lever_scale_m, 0 without a gravity term."""
        return 0.0 if self.lever_scale_m is None else 1.0 / self.lever_scale_m

    @property
    def cone_rad(self) -> float:
        """Friction cone half-angle atan(mu), radians."""
        return math.atan(self.friction_mu)


def antipodal_terms(closest: np.ndarray, surface_normals: np.ndarray, pairs: np.ndarray, *,
                    cone_rad: float) -> np.ndarray:
    """(..., P) radians by which each opposing pair's surface normals leave the friction cone (summed
    over its two sides; see :class:`VelvetEnergyConfig`).

    Args:
        closest: (..., C, 3) closest surface points of the contacts.
        surface_normals: (..., C, 3) outward unit surface normals there.
        pairs: (P, 2) contact indices (plus finger, minus finger).
    """
    qi, qj = closest[..., pairs[:, 0], :], closest[..., pairs[:, 1], :]
    mi, mj = surface_normals[..., pairs[:, 0], :], surface_normals[..., pairs[:, 1], :]
    u = qi - qj
    length = np.linalg.norm(u, axis=-1)
    unit = np.divide(u, length[..., None], out=np.zeros_like(u), where=length[..., None] > TOUCH_EPSILON_M)
    side_i = np.arccos(np.clip(np.einsum("...i,...i->...", mi, unit), -1.0, 1.0))
    side_j = np.arccos(np.clip(-np.einsum("...i,...i->...", mj, unit), -1.0, 1.0))
    terms = np.maximum(side_i - cone_rad, 0.0) + np.maximum(side_j - cone_rad, 0.0)
    return np.where(length > TOUCH_EPSILON_M, terms, 2.0 * (0.5 * math.pi - cone_rad))


def distance_field_normals(points: np.ndarray, closest: np.ndarray, face_normals: np.ndarray) -> np.ndarray:
    """(..., 3) outward unit normals of the distance field at (..., 3) points: the direction from the
    closest point to the point (its opposite inside), the face normal where the point touches.

    At an edge or a corner the closest triangle's normal is one of several; the distance field's
    direction is unique there and is what the planner's distance grid approximates (its gradient).
    """
    o = np.asarray(points, dtype=np.float64) - closest
    length = np.linalg.norm(o, axis=-1, keepdims=True)
    direction = np.divide(o, length, out=np.zeros_like(o), where=length > TOUCH_EPSILON_M)
    outside = np.einsum("...i,...i->...", direction, face_normals)[..., None] >= 0.0
    direction = np.where(outside, direction, -direction)
    return np.where(length > TOUCH_EPSILON_M, direction, face_normals)


def gravity_lever(center_of_mass: np.ndarray, closest: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """(...,) lever (m) of gravity about the grasp axis: the centre of mass's horizontal offset across
    the axis plus its height above it (0 below), gravity along the object frame's -z.

    Args:
        center_of_mass: (3,) object frame, metres.
        closest: (..., C, 3) closest surface points of the contacts.
        pairs: (P, 2) opposing contact indices; the axis runs through the mean of the pairs'
            midpoints along the mean of their directions (plus minus minus).
    """
    pairs = np.asarray(pairs)
    qi, qj = closest[..., pairs[:, 0], :], closest[..., pairs[:, 1], :]
    axis = (qi - qj).sum(axis=-2)
    length = np.linalg.norm(axis, axis=-1, keepdims=True)
    u = np.divide(axis, length, out=np.zeros_like(axis), where=length > TOUCH_EPSILON_M)
    r = np.asarray(center_of_mass, dtype=np.float64) - 0.5 * (qi + qj).mean(axis=-2)
    r = r - np.einsum("...i,...i->...", r, u)[..., None] * u
    across = np.abs(r[..., 1] * u[..., 0] - r[..., 0] * u[..., 1])
    lever = across + np.maximum(r[..., 2], 0.0)
    return np.where(length[..., 0] > TOUCH_EPSILON_M, lever, 0.0)


def velvet_energy(contacts: np.ndarray, normals: np.ndarray,
                  closest_points_and_normals: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
                  pairs: np.ndarray, *, config: VelvetEnergyConfig = VelvetEnergyConfig(),
                  center_of_mass: np.ndarray | None = None, width_pairs: np.ndarray | None = None) -> np.ndarray:
    """The velvet energy (:class:`VelvetEnergyConfig`) of a batch of states.

    Args:
        contacts / normals: (..., C, 3) contact points and outward unit contact normals, object frame.
        closest_points_and_normals: maps (N, 3) points to their closest surface points and the
            outward unit surface normals there (e.g. :meth:`ObjectGeometry.closest_points_and_normals`).
        pairs: (P, 2) indices of the opposing contacts (plus finger, minus finger).
        center_of_mass: (3,) the object's centre of mass (object frame) for the gravity term
            (None: no gravity term).
        width_pairs: (W, 2) indices of the contacts either side of a phalanx's centre line for the line
            term (None: no line term; see velvet.grasping.planner.width_pairs).

    Returns:
        (...,) energies (dimensionless, >= 0).
    """
    contacts = np.asarray(contacts, dtype=np.float64)
    closest, face_normals = closest_points_and_normals(contacts.reshape(-1, 3))
    closest = closest.reshape(contacts.shape)
    surface_normals = distance_field_normals(contacts, closest, face_normals.reshape(contacts.shape))
    alignment, dist = contact_energy_terms(contacts, normals, closest)
    energy = (config.alignment_weight * alignment + dist / config.distance_scale_m).sum(axis=-1)
    antipodal = antipodal_terms(closest, surface_normals, np.asarray(pairs), cone_rad=config.cone_rad)
    push = push_terms(normals, surface_normals, cone_rad=config.cone_rad)
    energy = energy + config.antipodal_weight * antipodal.sum(axis=-1) + config.push_weight * push.sum(axis=-1)
    if width_pairs is not None and len(width_pairs):
        w = np.asarray(width_pairs)
        energy = energy + config.line_weight * np.abs(dist[..., w[:, 0]] - dist[..., w[:, 1]]).sum(axis=-1) \
            / config.distance_scale_m
    if center_of_mass is not None and config.lever_scale_m is not None and len(pairs):
        energy = energy + gravity_lever(center_of_mass, closest, pairs) * config.inv_lever_scale
    return energy


def push_terms(normals: np.ndarray, surface_normals: np.ndarray, *, cone_rad: float) -> np.ndarray:
    """(..., C) radians by which each contact's normal (..., C, 3) leaves the friction cone of
    half-angle ``cone_rad`` about the inward surface normal (minus ``surface_normals`` (..., C, 3),
    unit) at its closest point (see :class:`VelvetEnergyConfig`)."""
    cos = -np.einsum("...i,...i->...", np.asarray(normals, dtype=np.float64), surface_normals)
    return np.maximum(np.arccos(np.clip(cos, -1.0, 1.0)) - cone_rad, 0.0)

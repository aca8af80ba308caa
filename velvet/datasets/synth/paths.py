"""Camera paths: a hand-held sweep over a marker table and a hemisphere around an object.

Poses are ``T_world_camera`` of OpenCV cameras (x right, y down, z forward). Paths are smooth (sums
of a few low-frequency sinusoids with random phases), as a hand-held camera moves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ... import geometry
from ...errors import ConfigError

__all__ = ["HandheldPathConfig", "HemispherePathConfig", "handheld_path", "hemisphere_path"]


@dataclass(frozen=True)
class HandheldPathConfig:
    """A hand-held sweep over the marker table (the marker-map training sequence).

    Attributes:
        distance_m: (min, max) distance from the camera to the point it looks at, metres.
        elevation_deg: (min, max) angle of the viewing ray above the table plane.
        roll_deg: maximum roll about the optical axis (either way).
        turns: revolutions around the table over the sequence.
        target_wander_m: (x, y) half-ranges over which the looked-at point wanders on the table.
        closeup_every: every n-th view is a close-up at the nearest distance aimed at one marker, so that
            some views see only one or two markers (0 = none).
    """

    distance_m: tuple[float, float] = (0.4, 1.0)
    elevation_deg: tuple[float, float] = (35.0, 80.0)
    roll_deg: float = 25.0
    turns: float = 1.25
    target_wander_m: tuple[float, float] = (0.25, 0.18)
    closeup_every: int = 7


@dataclass(frozen=True)
class HemispherePathConfig:
    """A hemisphere-like path around an object (the offline scanning stage).

    Attributes:
        distance_m: (min, max) camera distance from the object centre, metres (from 0.65 m the nearest
            surface of the widest object, the flat box with corners 0.12 m from its centre, stays beyond
            the sensor's 0.5 m minimum).
        elevation_deg: (min, max) elevation above the table plane; the path spirals between them.
        roll_deg: maximum roll (either way).
        turns: revolutions around the object.
        target_jitter_m: random offset of the looked-at point from the object centre, metres.
    """

    distance_m: tuple[float, float] = (0.65, 0.95)
    elevation_deg: tuple[float, float] = (25.0, 70.0)
    roll_deg: float = 10.0
    turns: float = 2.0
    target_jitter_m: float = 0.03


def _smooth(n: int, rng: np.random.Generator, *, harmonics: int = 3) -> np.ndarray:
    """(n,) smooth signal in [-1, 1]: a sum of low-frequency sinusoids with random phases."""
    t = np.linspace(0.0, 1.0, n, endpoint=False)
    signal = np.zeros(n)
    for k in range(1, harmonics + 1):
        signal += rng.normal() / k * np.sin(2 * np.pi * (k * t * rng.uniform(0.7, 1.6)) + rng.uniform(0, 2 * np.pi))
    peak = np.abs(signal).max()
    return signal / peak if peak > 0 else signal


def _check(n_views: int, pair: tuple[float, float], what: str) -> None:
    if n_views < 1:
        raise ConfigError(f"camera path: need at least one view, got {n_views}")
    if not (0 < pair[0] <= pair[1]):
        raise ConfigError(f"camera path: {what} range {pair} must be increasing and positive")


def handheld_path(n_views: int, *, marker_centres_world: np.ndarray, config: HandheldPathConfig = HandheldPathConfig(),
                  rng: np.random.Generator) -> np.ndarray:
    """(n_views, 4, 4) T_world_camera of a hand-held sweep over the table top (z = 0).

    ``marker_centres_world`` (M, 3) are the close-ups' aim points.
    """
    _check(n_views, config.distance_m, "distance")
    d_lo, d_hi = config.distance_m
    e_lo, e_hi = np.radians(config.elevation_deg)
    azimuth = rng.uniform(0, 2 * np.pi) + 2 * np.pi * config.turns * np.arange(n_views) / n_views
    azimuth = azimuth + 0.15 * _smooth(n_views, rng)
    distance = d_lo + (d_hi - d_lo) * (0.5 + 0.5 * _smooth(n_views, rng))
    elevation = e_lo + (e_hi - e_lo) * (0.5 + 0.5 * _smooth(n_views, rng))
    roll = np.radians(config.roll_deg) * _smooth(n_views, rng)
    targets = np.stack([config.target_wander_m[0] * _smooth(n_views, rng),
                        config.target_wander_m[1] * _smooth(n_views, rng), np.zeros(n_views)], -1)
    markers = np.asarray(marker_centres_world, dtype=np.float64).reshape(-1, 3)
    poses = []
    for k in range(n_views):
        target, dist = targets[k], distance[k]
        if config.closeup_every and len(markers) and k % config.closeup_every == config.closeup_every // 2:
            target = markers[int(rng.integers(0, len(markers)))]
            dist = d_lo
        direction = np.array([np.cos(elevation[k]) * np.cos(azimuth[k]), np.cos(elevation[k]) * np.sin(azimuth[k]),
                              np.sin(elevation[k])])
        poses.append(geometry.look_at(target + dist * direction, target, roll_rad=roll[k]))
    return np.stack(poses)


def hemisphere_path(n_views: int, *, centre_world: np.ndarray, config: HemispherePathConfig = HemispherePathConfig(),
                    rng: np.random.Generator) -> np.ndarray:
    """(n_views, 4, 4) T_world_camera spiralling around ``centre_world`` from low to high elevation."""
    _check(n_views, config.distance_m, "distance")
    d_lo, d_hi = config.distance_m
    e_lo, e_hi = np.radians(config.elevation_deg)
    s = np.arange(n_views) / max(n_views - 1, 1)
    azimuth = rng.uniform(0, 2 * np.pi) + 2 * np.pi * config.turns * s + 0.05 * _smooth(n_views, rng)
    elevation = e_lo + (e_hi - e_lo) * (0.5 - 0.5 * np.cos(np.pi * s)) + 0.05 * _smooth(n_views, rng)
    distance = d_lo + (d_hi - d_lo) * (0.5 + 0.5 * _smooth(n_views, rng))
    roll = np.radians(config.roll_deg) * _smooth(n_views, rng)
    centre = np.asarray(centre_world, dtype=np.float64)
    poses = []
    for k in range(n_views):
        target = centre + rng.normal(0.0, config.target_jitter_m / np.sqrt(3), 3)
        direction = np.array([np.cos(elevation[k]) * np.cos(azimuth[k]), np.cos(elevation[k]) * np.sin(azimuth[k]),
                              np.sin(elevation[k])])
        poses.append(geometry.look_at(target + distance[k] * direction, target, roll_rad=roll[k]))
    return np.stack(poses)

"""Which input is the likelier fault when marker sizes and depth disagree: depth units, markers.json or camera.json.

Every marker observation gives two ranges to its centre: from its edge-fitted corners and the printed length
in markers.json (``size_range_m``, which scales with fx·L), and from the depth plane (``depth_range_m``, which
scales with the depth units). Their ratio ``k = depth_range / size_range`` tells the three faults apart by its
pattern, not by its value alone:

- a wrong ``depth_scale`` (camera.json) or a wrong marker length (markers.json) gives ONE common ratio on
  every observation. Depth units go wrong by round factors (a 16-bit PNG in mm read as 1/5000 m, ...), so
  a ratio near 2, 5, 10, 1000, ... or their inverses points at ``depth_scale``; printed markers are made in
  round sizes, so a ratio that turns the stated length into a multiple of 5 mm points at markers.json;
- wrong intrinsics (cx, cy, fx, fy in camera.json) bend the rays the depth is back-projected along and the
  rays the corners are measured on differently across the image, so the ratio varies from marker to marker
  far beyond the depth noise — which neither a wrong length nor wrong units can cause. A common ratio
  that is neither round nor gives a round length is reported with fx/fy as a candidate.

Notation: L the length in markers.json; if the depth is right the true length is k·L; if the markers are
right the true depth scale (units per metre) is ``depth_scale · k``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

__all__ = ["FaultDiagnosis", "diagnose_range_mismatch"]

#: Ratios by which declared depth units are typically wrong (mm vs 1/5000 m vs 1/10000 m vs m, doubled).
UNIT_RATIOS = (2.0, 2.5, 4.0, 5.0, 10.0, 100.0, 1000.0)
#: A common ratio within this relative distance of a unit ratio is "round" (measured ratios scatter 0.1-1 %).
UNIT_RATIO_TOLERANCE = 0.03
#: Printed marker sizes are multiples of this (m): 40, 50, 60, 100 mm boards.
ROUND_LENGTH_STEP_M = 0.005
#: An implied length within this of a round size (m) counts as round (edge sizes are good to ~0.1 %).
ROUND_LENGTH_TOLERANCE_M = 0.0003
#: Relative scatter of the per-observation ratio above which it is not one common ratio (m/m): depth
#: noise and edge fits give 0.1-0.5 % on the synthetic Xtion, a wrong cx of 40 px gives ~2 %.
COMMON_RATIO_MAX_SCATTER = 0.01
#: A common ratio within this of 1 means sizes and depth agree (m/m): twice the largest scale error the
#: depth self-calibration leaves uncorrected on nominal recordings (~0.3 %).
AGREEMENT_TOLERANCE = 0.006
#: Fewer usable observations than this give no diagnosis.
MIN_OBSERVATIONS = 8


@dataclass(frozen=True)
class FaultDiagnosis:
    """The likelier fault behind a size/depth disagreement.

    Attributes:
        likely: ``"none"`` (sizes and depth agree), ``"depth_scale"``, ``"markers_json"``, ``"intrinsics"``
            or ``"unclear"``.
        ratio: median depth_range / size_range over the observations.
        scatter: robust relative scatter of that ratio (1.4826 · MAD / median).
        observations: how many observations it rests on.
        evidence: one sentence a user can check, with the numbers.
        suggestion: what to change, naming the file and the value.
    """

    likely: str
    ratio: float
    scatter: float
    observations: int
    evidence: str
    suggestion: str

    def describe(self) -> str:
        culprit = {"depth_scale": "depth_scale in camera.json", "markers_json": "the marker length in markers.json",
                   "intrinsics": "the intrinsics in camera.json", "unclear": "unclear", "none": "none"}[self.likely]
        return f"likelier fault: {culprit} - {self.evidence}; {self.suggestion}"

    def to_dict(self) -> dict:
        return {"likely": self.likely, "ratio": self.ratio, "scatter": self.scatter,
                "observations": self.observations, "evidence": self.evidence, "suggestion": self.suggestion}


def _nearest_unit_ratio(ratio: float) -> float | None:
    for r in UNIT_RATIOS:
        for candidate in (r, 1.0 / r):
            if abs(ratio / candidate - 1.0) <= UNIT_RATIO_TOLERANCE:
                return candidate
    return None


def _round_length(length_m: float) -> bool:
    steps = length_m / ROUND_LENGTH_STEP_M
    return abs(steps - round(steps)) * ROUND_LENGTH_STEP_M <= ROUND_LENGTH_TOLERANCE_M and round(steps) > 0


def diagnose_range_mismatch(observations: Sequence, *, depth_scale: float, lengths_m: Sequence[float]
                            ) -> FaultDiagnosis | None:
    """Name the likelier of depth units / marker lengths / intrinsics from observations' two ranges.

    Args:
        observations: marker observations (accepted or rejected) with ``size_range_m`` and
            ``depth_range_m`` (NaN where unknown), metres.
        depth_scale: camera.json's depth_scale (stored units per metre).
        lengths_m: the marker lengths in markers.json, metres.

    Returns:
        The diagnosis, or None with fewer than :data:`MIN_OBSERVATIONS` observations having both ranges.
    """
    ratios = np.array([o.depth_range_m / o.size_range_m for o in observations
                       if np.isfinite(getattr(o, "size_range_m", np.nan))
                       and np.isfinite(getattr(o, "depth_range_m", np.nan))
                       and o.size_range_m > 0 and o.depth_range_m > 0])
    if len(ratios) < MIN_OBSERVATIONS:
        return None
    k = float(np.median(ratios))
    scatter = float(1.4826 * np.median(np.abs(ratios - k)) / k)
    n = len(ratios)
    if scatter > COMMON_RATIO_MAX_SCATTER:
        return FaultDiagnosis(
            "intrinsics", k, scatter, n,
            f"the depth-to-marker range ratio varies by {100 * scatter:.1f} % between the {n} marker observations "
            f"(median {k:.4f}); a wrong marker length or depth scale would give one common ratio",
            "check cx, cy, fx, fy in camera.json (calibrate the camera, e.g. with a ChArUco board)")
    if abs(k - 1.0) <= AGREEMENT_TOLERANCE:
        return FaultDiagnosis("none", k, scatter, n,
                              f"depth and marker sizes agree (ratio {k:.4f} on {n} observations)", "nothing to change")
    unit = _nearest_unit_ratio(k)
    if unit is not None:
        return FaultDiagnosis(
            "depth_scale", k, scatter, n,
            f"the depth is {k:.3f}x the range the markers give, on all {n} observations alike, and "
            f"{unit:g} is a factor by which depth units are typically mistaken",
            f"set depth_scale in camera.json to {depth_scale * k:.6g} (now {depth_scale:g}) if the markers are right")
    implied = [k * L for L in lengths_m]
    if implied and all(_round_length(L) for L in implied):
        shown = ", ".join(f"{1000 * L:.1f} mm -> {1000 * M:.1f} mm" for L, M in zip(lengths_m, implied))
        return FaultDiagnosis(
            "markers_json", k, scatter, n,
            f"one common ratio {k:.4f} on all {n} observations turns the markers.json length(s) into round "
            f"print sizes ({shown})",
            "measure the printed black square and fix marker_length_m in markers.json")
    return FaultDiagnosis(
        "unclear", k, scatter, n,
        f"one common ratio {k:.4f} on all {n} observations: a marker length {100 * (k - 1):+.1f} % off, a "
        f"depth scale {100 * (1 / k - 1):+.1f} % off, or fx and fy {100 * (1 / k - 1):+.1f} % off give the same",
        "measure a printed marker first (markers.json), then check fx/fy in camera.json (calibrate the camera)")

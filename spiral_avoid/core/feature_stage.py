"""The feature stage (no rclpy): camera bearing + roll/pitch -> de-rotated features and their rates, and
the intruder's apparent size and expansion rate.

One definition for every runtime: the ``feature_ingest`` node (after it has paired a bearing with the
attitude of its instant and its size) and the in-process pipeline both call :meth:`FeatureStage.frame`
and :meth:`FeatureStage.size`:

- a bearing in the camera frame goes through the camera mount into the body frame, is levelled with roll
  and pitch (eq. 19, :func:`~spiral_avoid.core.geometry.derotate_bearing`) and fused by the feature-rate
  filter at its stamp (:class:`~spiral_avoid.core.rates.FeatureRateFilter`);
- a size is fused once per stamp by the expansion-rate filter
  (:class:`~spiral_avoid.core.size_rate.SizeRateFilter`); :meth:`FeatureStage.size_estimate` reports it
  only while sizes arrive (the last one within the filter's ``max_gap_s``), so a camera that stops
  reporting sizes stops feeding the overtaking cue in every runtime alike.

Bad input raises :class:`~spiral_avoid.core.errors.InvalidInputError` with a one-line reason.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from numpy.typing import ArrayLike

from spiral_avoid.core.geometry import Mat3, derotate_bearing, mount_from_rpy
from spiral_avoid.core.history import SNAP_S
from spiral_avoid.core.rates import FeatureEstimate, FeatureRateFilter, RateFilterConfig
from spiral_avoid.core.size_rate import SizeEstimate, SizeFilterConfig, SizeRateFilter


def camera_mount(params: Mapping[str, Mapping[str, Any]]) -> Mat3 | None:
    """The camera mount of the parameters (``camera_mount_rpy_rad``: the feature-ingest stage's, which
    defaults to the simulator's camera), so every runtime de-rotates through the same mount."""
    for node in ("feature_ingest", "quadrotor_sim"):
        rpy = params.get(node, {}).get("camera_mount_rpy_rad")
        if rpy is not None:
            return mount_from_rpy(rpy)
    return None


class FeatureStage:
    """De-rotation, the feature-rate filter and the size filter of one camera; ``mount``: body <- camera
    rotation (None: the camera is the body frame)."""

    def __init__(self, rate_cfg: RateFilterConfig, size_cfg: SizeFilterConfig, mount: Mat3 | None) -> None:
        self.mount = mount
        self.filter = FeatureRateFilter(rate_cfg)
        self.size_filter = SizeRateFilter(size_cfg)
        self.last_size_t: float | None = None
        """Stamp (s) of the last size fused, None before the first."""

    @classmethod
    def from_params(cls, p: Mapping[str, Any], mount: Mat3 | None) -> FeatureStage:
        """From ``load_params()["feature_ingest"]`` (or a node's declared parameters) and the mount."""
        return cls(RateFilterConfig.from_params(p), SizeFilterConfig.from_params(p), mount)

    @classmethod
    def from_mount_rpy(cls, p: Mapping[str, Any], rpy: Sequence[float]) -> FeatureStage:
        """As :meth:`from_params`, the mount given as roll, pitch, yaw (rad)."""
        return cls.from_params(p, mount_from_rpy(rpy))

    def frame(self, t: float, bearing_cam: ArrayLike, roll: float, pitch: float) -> FeatureEstimate:
        """Fuse the bearing (camera frame, any non-zero length) of the frame taken at ``t`` (s) with the
        vehicle's ``roll`` and ``pitch`` (rad) of that instant; the filter's estimate at ``t``."""
        f = derotate_bearing(bearing_cam, roll, pitch, mount=self.mount)
        return self.filter.update(t, f.sigma, f.gamma)

    def size(self, t: float, theta: float) -> bool:
        """Fuse the apparent size ``theta`` (rad) of the frame at ``t`` (s); False when one of that stamp
        was fused already (a size counts once)."""
        if self.last_size_t is not None and abs(t - self.last_size_t) <= SNAP_S:
            return False
        self.size_filter.update(t, theta)
        self.last_size_t = t
        return True

    def size_estimate(self, t: float) -> SizeEstimate | None:
        """The size estimate predicted to ``t`` (s) while sizes arrive, else None."""
        last = self.last_size_t
        if last is None or t - last > self.size_filter.cfg.max_gap_s:
            return None
        return self.size_filter.estimate(t)

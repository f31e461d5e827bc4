"""Vision front end: KLT tracking, robust image motion, marker detection, frame sources.

See docs/vision.md.
"""

from continuum_servo.vision.image import as_gray, texture_stats
from continuum_servo.vision.markers import (
    ArucoMarkerDetector,
    DotMarkerDetector,
    MarkerDetector,
    MarkerSearch,
    make_marker_detector,
    quad_centre,
)
from continuum_servo.vision.motion import AGGREGATORS, ImageMotion, SimilarityFit
from continuum_servo.vision.sources import (
    CameraSource,
    FrameSource,
    ImageFolderSource,
    SimulatorSource,
    VideoFileSource,
    open_source,
)
from continuum_servo.vision.tracker import FeatureTracker, TrackerConfig, measure_motion

__all__ = [
    "AGGREGATORS",
    "ArucoMarkerDetector",
    "CameraSource",
    "DotMarkerDetector",
    "FeatureTracker",
    "FrameSource",
    "ImageFolderSource",
    "ImageMotion",
    "MarkerDetector",
    "MarkerSearch",
    "SimilarityFit",
    "SimulatorSource",
    "TrackerConfig",
    "VideoFileSource",
    "as_gray",
    "make_marker_detector",
    "measure_motion",
    "open_source",
    "quad_centre",
    "texture_stats",
]

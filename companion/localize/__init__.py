"""Localisation: local-clustering refinement (paper eq. 6-10), distance (eq. 11), pixel -> NED transforms
(eq. 12-13) and the temporal sleeve tracker. Pure numpy / OpenCV; nothing here touches I/O."""

from companion.localize.distance import SleeveDistance, sleeve_distance
from companion.localize.kmeans import Clusters1D, kmeans_1d, kmeans_1d_lloyd
from companion.localize.refine import Refinement, refine_box, roi_bounds
from companion.localize.tracker import SleeveTracker, TrackerState, estimate_of, tracker_step
from companion.localize.transforms import (
    axis_yaw_ned,
    camera_to_ned,
    interpolate_vehicle_state,
    observe,
    pixel_to_camera,
)

__all__ = [
    "Clusters1D",
    "Refinement",
    "SleeveDistance",
    "SleeveTracker",
    "TrackerState",
    "axis_yaw_ned",
    "camera_to_ned",
    "estimate_of",
    "interpolate_vehicle_state",
    "kmeans_1d",
    "kmeans_1d_lloyd",
    "observe",
    "pixel_to_camera",
    "refine_box",
    "roi_bounds",
    "sleeve_distance",
    "tracker_step",
]

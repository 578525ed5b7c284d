"""Frame sources: live D455 and RealSense recordings, MCAP recordings, the synthetic D455; MCAP writing.

Public surface (import from here)::

    FrameSource, BaseSource, open_source, open_recording,       # companion.camera.base
    SOURCE_KINDS
    McapSource, RecordingTruncatedError, StampPairer,           # companion.camera.mcap_source
    check_mcap_file, list_topics
    McapWriter, FrameTopics, to_jsonable                        # companion.camera.mcap_writer
    RealSenseSource                                             # companion.camera.realsense
    SyntheticSource, hover_pose_provider                        # companion.camera.synthetic

Importing this package imports neither pyrealsense2 nor the renderer.
"""

from __future__ import annotations

from companion.camera.base import SOURCE_KINDS, BaseSource, FrameSource, open_recording, open_source
from companion.camera.mcap_source import (
    McapSource,
    RecordingTruncatedError,
    StampPairer,
    check_mcap_file,
    list_topics,
)
from companion.camera.mcap_writer import FrameTopics, McapWriter, to_jsonable
from companion.camera.realsense import RealSenseSource
from companion.camera.synthetic import SyntheticSource, hover_pose_provider

__all__ = [
    "SOURCE_KINDS",
    "BaseSource",
    "FrameSource",
    "FrameTopics",
    "McapSource",
    "McapWriter",
    "RealSenseSource",
    "RecordingTruncatedError",
    "StampPairer",
    "SyntheticSource",
    "check_mcap_file",
    "hover_pose_provider",
    "list_topics",
    "open_recording",
    "open_source",
    "to_jsonable",
]

"""edge: live markerless body tracking, corrected and resampled for VR."""

__version__ = "0.1.0"
FORMAT = "SKEL/1"

"""Sensor publishers for the camera machines: the I/O side (cameras, SDKs, MQTT).

``standin`` replays bundled Kinect v2 recordings (``edge demo``), ``kinect`` reads a Kinect v2
through the Kinect for Windows SDK 2.0 (``edge sensor kinect``), ``webcam`` runs MediaPipe Pose on
a webcam or a video file (``edge sensor webcam``); ``publish`` is the MQTT side they share.
"""

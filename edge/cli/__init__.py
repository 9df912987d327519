"""The ``edge`` command: thin click commands, each loading config and calling one function."""

from edge.cli import admin, appliance, calibrate, client, offline, osc, sensor
from edge.cli.base import cli, main

__all__ = ["admin", "appliance", "calibrate", "cli", "client", "main", "offline", "osc",
           "sensor"]

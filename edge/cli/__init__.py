"""The ``edge`` command: thin click commands, each loading config and calling one function."""

from edge.cli import admin, appliance, client, offline, osc
from edge.cli.base import cli, main

__all__ = ["admin", "appliance", "cli", "client", "main", "offline", "osc"]

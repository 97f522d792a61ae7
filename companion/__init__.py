"""The onboard companion service: MAVLink link, mission protocol, sensing, logs, CLI."""

__version__ = "0.1.0"

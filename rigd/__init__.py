"""rigd: the controller daemon of an automatic robotic charging station."""

__version__ = "0.1.0"

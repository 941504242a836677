"""wmmd: real-time control daemon for a wheeled mobile manipulator."""

__version__ = "0.1.0"

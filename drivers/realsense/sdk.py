"""The one place pyrealsense2 is imported (lazily)."""
from __future__ import annotations

from drivers.errors import MissingExtraError

EXTRA = "realsense"


def import_rs():
    """pyrealsense2, or MissingExtraError naming the pip extra (it also needs the system libusb-1.0)."""
    try:
        import pyrealsense2
    except ImportError as error:
        if "libusb" in str(error):  # the wheel is there, its system library is not
            raise MissingExtraError("pyrealsense2 with the system libusb-1.0 (sudo apt install libusb-1.0-0)",
                                    EXTRA) from error
        raise MissingExtraError(getattr(error, "name", None) or "pyrealsense2", EXTRA) from error
    return pyrealsense2

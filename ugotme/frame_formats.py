"""Frame format names and size limits: the one vocabulary of the wire protocol and the runtime.

Named as ROS 2 ``sensor_msgs`` names them (``CompressedImage.format`` "jpeg", ``Image.encoding``
"bgr8"/"rgb8"), so a bridge node maps 1:1. The runtime's frame check (``runtime/frames/decode.py``
``check_frame``) enforces the limits where frames enter; the wire only carries the names.
"""

from __future__ import annotations

__all__ = ["FORMAT_JPEG", "FORMAT_BGR8", "FORMAT_RGB8", "FRAME_FORMATS", "RAW_FORMATS", "MAX_SIDE",
           "DEFAULT_MAX_PIXELS"]

FORMAT_JPEG = "jpeg"
FORMAT_BGR8 = "bgr8"
FORMAT_RGB8 = "rgb8"
FRAME_FORMATS: tuple[str, ...] = (FORMAT_JPEG, FORMAT_BGR8, FORMAT_RGB8)
RAW_FORMATS: tuple[str, ...] = (FORMAT_BGR8, FORMAT_RGB8)
# Largest frame side accepted (width and height alike), for every format.
MAX_SIDE = 16384
# Largest frame decoded by default, in pixels (8192 x 8192: 192 MiB once decoded to BGR).
DEFAULT_MAX_PIXELS = 8192 * 8192

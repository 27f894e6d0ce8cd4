"""Reading back the pictures the pipeline draws (tests open what they check, not just its size)."""

from pathlib import Path

import cv2
import numpy as np

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def read_png(path: Path) -> np.ndarray:
    """The PNG at ``path`` as an (H, W, 3) uint8 RGB array; fails on anything that is not a whole PNG."""
    data = Path(path).read_bytes()
    assert data.startswith(PNG_SIGNATURE), f"{path} is not a PNG"
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None, f"{path} does not decode"
    return image[..., ::-1]


def is_figure(image: np.ndarray, width_in: float, height_in: float, dpi: int = 110) -> bool:
    """``image`` is a matplotlib figure of that size saved at ``dpi`` (``pipeline.viz._saved``): its pixel
    size to within the one pixel matplotlib's rounding may take off."""
    height, width, channels = image.shape
    return channels == 3 and abs(height - height_in * dpi) <= 1 and abs(width - width_in * dpi) <= 1

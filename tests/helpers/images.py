"""Checks of written figures and frames."""

import numpy as np
from PIL import Image


def assert_png(path, min_bytes=5_000):
    """A PNG file of at least `min_bytes` that is not blank."""
    assert path.is_file() and path.stat().st_size > min_bytes, path
    with Image.open(path) as image:
        assert image.format == "PNG", path
        pixels = np.asarray(image.convert("RGB"), float)
    assert pixels.std() > 5, f"{path} looks blank"

"""Sizes that follow from a config: the LiDAR encoders' outputs and the critic's input."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    pass



def conv_output_length(num_beams: int, kernels: tuple[int, ...], strides: tuple[int, ...]) -> int:
    """Output positions left by a VALID-padded 1-D conv stack on `num_beams` inputs (0 when a
    kernel is wider than what reaches it)."""
    length = num_beams
    for kernel, stride in zip(kernels, strides):
        length = (length - kernel) // stride + 1 if length >= kernel else 0
    return length


def pool_sectors(num_beams: int, pool_beams: int) -> int:
    """Sectors of lidar_encoder="minpool" or "convpool" on `num_beams` ranges:
    ceil(num_beams / pool_beams)."""
    return -(-num_beams // pool_beams)

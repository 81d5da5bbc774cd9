"""A ring buffer of time frames whose any ``capacity`` consecutive frames are one contiguous view."""

from __future__ import annotations

import torch

__all__ = ["Ring"]


class Ring:
    """Ring buffer over time of ``(capacity, h, w, c)`` frames, stored twice.

    Frame ``p`` lives at rows ``p % capacity`` and ``p % capacity + capacity``; any
    ``capacity`` consecutive frames are then one contiguous slice, so reading the taps
    of new outputs needs no copy and no wrap-around logic. Reads are checked against
    the positions the ring holds (the last ``capacity`` written).

    Parameters
    ----------
    capacity : int
        Frames held.
    frame : tuple of int
        Shape of one frame, e.g. ``(h, w, channels)``.
    dtype : torch.dtype
    """

    def __init__(self, capacity: int, frame: tuple[int, ...], dtype: torch.dtype):
        self.capacity = capacity
        self.data = torch.zeros((2 * capacity, *frame), dtype=dtype)
        self.end = 0  # one past the newest position written

    def clear(self) -> None:
        """Zero the frames and forget the positions written."""
        self.data.zero_()
        self.end = 0

    def write(self, start: int, frames: torch.Tensor) -> None:
        """Store ``frames`` (n, h, w, c), n <= capacity, as positions ``start .. start + n - 1``."""
        n = frames.shape[0]
        if n > self.capacity:
            raise RuntimeError(f"ring write of {n} frames; it holds {self.capacity}")
        self.end = max(self.end, start + n)
        i = start % self.capacity
        first = min(n, self.capacity - i)  # frames before the wrap
        for row in (i, i + self.capacity):
            self.data[row : row + first] = frames[:first]
        if first < n:
            for row in (0, self.capacity):
                self.data[row : row + n - first] = frames[first:]

    def read(self, start: int, n: int) -> torch.Tensor:
        """Positions ``start .. start + n - 1`` (n <= capacity) as a contiguous view (n, h, w, c)."""
        if start < self.end - self.capacity or start + n > self.end:
            # A geometry bug would otherwise read stale or unwritten frames silently.
            raise RuntimeError(
                f"ring read of positions {start}..{start + n - 1}; it holds "
                f"{max(0, self.end - self.capacity)}..{self.end - 1}"
            )
        i = start % self.capacity
        return self.data[i : i + n]
